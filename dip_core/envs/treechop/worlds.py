"""Generated Crafter worlds, cached on disk and in memory, so a new world per episode is cheap.

Crafter generates a 64x64 world from simplex noise. With ``numba`` installed (a dependency),
``opensimplex`` compiles its noise functions and a world takes ~50 ms instead of ~0.8 s; the
result is bit-identical. That is still too slow for a reset, so each world is generated once,
stored as a compressed pickle of its state (~6 KB), and every reset unpickles a fresh copy
(~0.3 ms). :func:`ensure_worlds` fills the cache for a list of seeds in parallel, with a progress
bar; a seed missing from the cache is generated on first use.

Cache layout: ``<root>/<key>/world_<seed>.pkl.z`` where ``key`` names the generator version and
the settings that change a world's state (peaceful removes hostile creatures). Files are written
to a temporary name and renamed, so a crash never leaves a half-written world. The cache holds
pickles: only point it at folders this tool wrote.
"""

from __future__ import annotations

import hashlib
import logging
import os
import pickle
import zlib
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from importlib.metadata import version
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from crafter import constants, engine, objects, worldgen
from tqdm import tqdm

from dip_core.run.lifeline import die_with_parent, parent_death_signal_ok

logger = logging.getLogger(__name__)
AREA = (64, 64)
CHUNK = (12, 12)
GENERATOR_VERSION = 2
"""Bump when the stored state of a world changes (invalidates every cache). 2: the pickles name
``PeacefulPlayer`` by its module, which moved to ``dip_core.envs.treechop.worlds``."""


class PeacefulPlayer(objects.Player):
    """A player whose food, drink and energy never run down."""

    def _update_life_stats(self) -> None:
        pass


def generate(world_seed: int, peaceful: bool) -> tuple[engine.World, objects.Player]:
    """Generate a Crafter world from scratch (slow); hostile creatures removed if ``peaceful``."""
    world = engine.World(AREA, constants.materials, CHUNK)
    world.reset(seed=world_seed)
    player = (PeacefulPlayer if peaceful else objects.Player)(world, (AREA[0] // 2, AREA[1] // 2))
    world.add(player)
    worldgen.generate_world(world, player)
    if peaceful:
        for obj in world.objects:
            if isinstance(obj, objects.Zombie | objects.Skeleton):
                world.remove(obj)
    return world, player


def _encode(state: tuple[engine.World, objects.Player]) -> bytes:
    return zlib.compress(pickle.dumps(state, protocol=pickle.HIGHEST_PROTOCOL), 1)


def _generate_encoded(args: tuple[int, bool]) -> tuple[int, bytes]:
    seed, peaceful = args
    return seed, _encode(generate(seed, peaceful))


def cache_key(peaceful: bool) -> str:
    return f"v{GENERATOR_VERSION}-crafter{version('crafter')}-{'peaceful' if peaceful else 'full'}"


class WorldBank:
    """Worlds of one kind (peaceful or not): memory first, then the disk cache, then generation.

    ``root=None`` keeps worlds in memory only.
    """

    def __init__(self, root: str | Path | None, peaceful: bool) -> None:
        self.peaceful = peaceful
        self.folder = None if root is None else Path(root) / cache_key(peaceful)
        self._blobs: dict[int, bytes] = {}
        self.generated = 0
        """Worlds this bank had to generate (cache misses)."""

    def path(self, seed: int) -> Path:
        assert self.folder is not None
        return self.folder / f"world_{seed}.pkl.z"

    def has(self, seed: int) -> bool:
        return seed in self._blobs or (self.folder is not None and self.path(seed).is_file())

    def load(self, seed: int) -> tuple[engine.World, objects.Player]:
        """A fresh copy of world ``seed`` (the player at its start, objects as generated)."""
        blob = self._blobs.get(seed)
        if blob is None:
            blob = self._read(seed)
            if blob is None:
                _, blob = _generate_encoded((seed, self.peaceful))
                self.generated += 1
                self._write(seed, blob)
            self._blobs[seed] = blob
        return pickle.loads(zlib.decompress(blob))

    def _read(self, seed: int) -> bytes | None:
        if self.folder is None:
            return None
        try:
            blob = self.path(seed).read_bytes()
            zlib.decompress(blob)  # a damaged file is regenerated, not trusted
        except (FileNotFoundError, zlib.error):
            return None
        return blob

    def _write(self, seed: int, blob: bytes) -> None:
        if self.folder is None:
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.path(seed)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(blob)
        os.replace(tmp, path)

    def ensure(self, seeds: Iterable[int], *, workers: int | None = None, progress: bool = True):
        """Generate the worlds of ``seeds`` missing from the cache, in parallel; returns how many."""
        missing = sorted({int(s) for s in seeds if not self.has(int(s))})
        if not missing:
            return 0
        workers = max(1, min(workers or os.cpu_count() or 1, len(missing)))
        bar = tqdm(total=len(missing), desc="worlds", unit="world", disable=not progress)
        jobs = [(s, self.peaceful) for s in missing]
        if workers > 1:
            try:
                with ProcessPoolExecutor(
                    workers,
                    mp_context=get_context("spawn"),
                    initializer=die_with_parent,  # a killed run leaves no worker behind
                    initargs=(os.getpid(), parent_death_signal_ok()),
                ) as pool:
                    self._store_all(pool.map(_generate_encoded, jobs, chunksize=8), bar)
            except BrokenProcessPool:
                # e.g. a __main__ read from stdin cannot be re-imported by a spawned worker
                logger.warning("world generation workers failed; generating in this process")
        rest = [job for job in jobs if not self.has(job[0])]
        self._store_all(map(_generate_encoded, rest), bar)
        bar.close()
        self.generated += len(missing)
        return len(missing)

    def _store_all(self, results: Iterable[tuple[int, bytes]], bar: tqdm) -> None:
        for seed, blob in results:
            self._write(seed, blob)
            if self.folder is None:
                self._blobs[seed] = blob
            bar.update(1)


_BANKS: dict[tuple[str | None, bool], WorldBank] = {}


def bank(root: str | Path | None, peaceful: bool) -> WorldBank:
    """The process-wide bank for ``root`` (shared by every env in a process)."""
    key = (None if root is None else str(Path(root).resolve()), peaceful)
    if key not in _BANKS:
        _BANKS[key] = WorldBank(root, peaceful)
    return _BANKS[key]


def ensure_worlds(
    root: str | Path | None, peaceful: bool, seeds: Sequence[int], *, progress: bool = True
) -> int:
    """Fill the disk cache for ``seeds`` (generated once in parallel, reused by every run)."""
    return bank(root, peaceful).ensure(seeds, progress=progress)


def content_key(state: tuple[engine.World, objects.Player]) -> str:
    """What makes two worlds the same: the material map and the player's start."""
    world, player = state
    raw = np.ascontiguousarray(world._mat_map).tobytes() + np.asarray(player.pos).tobytes()
    return hashlib.blake2b(raw, digest_size=16).hexdigest()


def check_content_disjoint(
    root: str | Path | None, peaceful: bool, train: Sequence[int], apart: Sequence[int]
) -> None:
    """Raise if a training world has the terrain of a world in ``apart`` (validation or
    held-out): evaluation there would replay a training world under another seed."""
    b = bank(root, peaceful)
    held = {content_key(b.load(int(s))): int(s) for s in apart}
    for seed in train:
        other = held.get(content_key(b.load(int(seed))))
        if other is not None:
            raise ValueError(
                f"training world {seed} has the same terrain as world {other} of the validation"
                " or held-out set; move train_seed_start or the other split's start"
            )


__all__ = [
    "PeacefulPlayer", "WorldBank", "bank", "cache_key", "check_content_disjoint", "content_key",
    "ensure_worlds", "generate",
]  # fmt: skip
