"""A small preference store with real TreeChop clips, for trying, testing and benchmarking the UI.

Expert episodes (the scripted :class:`~dip_core.envs.treechop.expert.TreeChopExpert`) and uniform-random episodes
are cut into segments of ``segment_length`` steps; demo segments are paired with random ones as
auto-labelled ``auto`` pairs (demo side alternating, as the trainer does by default), and random
segments are paired with each other as agent-vs-agent ``query`` pairs. Embeddings are a stand-in
(a coarse subsample of the pixels): the labeler never reads them.

Example (takes a few seconds)::

    python -m dip_core.data.sample_store /tmp/prefs.sqlite && dip-rl label --store /tmp/prefs.sqlite
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from dip_core.data.recording import rollout
from dip_core.envs.treechop.env import TreeChopConfig, TreeChopEnv
from dip_core.envs.treechop.expert import TreeChopExpert
from dip_core.store import PreferenceStore, SegmentIn


@dataclasses.dataclass(frozen=True)
class SampleStore:
    """Ids of what :func:`make_sample_store` wrote."""

    path: Path
    auto_pairs: list[int]
    query_pairs: list[int]


def _stand_in_embeddings(frames: np.ndarray) -> np.ndarray:
    """(L, 48) float32: every 256th pixel value, scaled to [0, 1]."""
    flat = frames.reshape(frames.shape[0], -1)[:, ::256]
    return (flat[:, :48] / 255.0).astype(np.float32)


def _segments(
    frames: np.ndarray, actions: np.ndarray, source: str, episode: str, length: int
) -> list[SegmentIn]:
    """Non-overlapping segments; frame ``t`` is the observation before action ``t``."""
    out = []
    for start in range(0, len(actions) - length + 1, length):
        clip = np.ascontiguousarray(frames[start : start + length])
        out.append(
            SegmentIn(
                source=source,
                episode=episode,
                start=start,
                embeddings=_stand_in_embeddings(clip),
                actions=actions[start : start + length],
                clip=clip,
            )
        )
    return out


def record_segments(
    n_demo: int, n_agent: int, *, segment_length: int = 20, seed: int = 0
) -> tuple[list[SegmentIn], list[SegmentIn]]:
    """At least ``n_demo`` expert and ``n_agent`` random-policy segments of real TreeChop frames."""
    rng = np.random.default_rng(seed)
    env = TreeChopEnv(semantic_info=True, max_steps=max(4 * segment_length, 60))
    demos: list[SegmentIn] = []
    agents: list[SegmentIn] = []
    episode = 0
    while len(demos) < n_demo or len(agents) < n_agent:
        expert = len(demos) < n_demo
        noise = 0.25 if episode % 2 else 0.1  # noisy experts give longer demos
        policy = TreeChopExpert(env.material_ids, noise=noise, rng=rng) if expert else None
        ep = rollout(env, policy, seed=seed + episode, rng=rng)
        name = f"{'demo' if expert else 'random'}-{episode:03d}"
        segs = _segments(ep.frames, ep.actions, "demo" if expert else "agent", name, segment_length)
        (demos if expert else agents).extend(segs)
        episode += 1
        if episode > 50 * (n_demo + n_agent + 1):
            raise RuntimeError("could not record enough segments; lower segment_length")
    return demos[:n_demo], agents[:n_agent]


def make_sample_store(
    path: str | Path,
    *,
    n_auto: int = 4,
    n_query: int = 3,
    segment_length: int = 20,
    seed: int = 0,
) -> SampleStore:
    """Write a store with ``n_auto`` demo-vs-agent and ``n_query`` agent-vs-agent pairs."""
    demos, agents = record_segments(
        n_auto, n_auto + 2 * n_query, segment_length=segment_length, seed=seed
    )
    with PreferenceStore.open(path) as store:
        store.set_task(TreeChopConfig().task())
        auto = store.add_auto_pairs(demos, agents[:n_auto])
        ids = store.add_segments(agents[n_auto:])
        query = store.add_pairs(list(zip(ids[0::2], ids[1::2], strict=True)), "query")
    return SampleStore(Path(path), auto, query)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("path", type=Path, help="store file to create")
    parser.add_argument("--auto", type=int, default=4, help="demo-vs-agent pairs")
    parser.add_argument("--query", type=int, default=3, help="agent-vs-agent pairs")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    made = make_sample_store(args.path, n_auto=args.auto, n_query=args.query, seed=args.seed)
    print(f"{made.path}: {len(made.auto_pairs)} auto pairs, {len(made.query_pairs)} query pairs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
