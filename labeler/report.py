"""``dip-rl report STORE``: what people did with a preference store, for the researcher.

Per person: live answers (and skips, undos), seconds per answer, agreement with the auto label
on the demo-vs-agent pairs they reviewed, and **position bias** from the view log the labeler
keeps beside the store (``<store>.views.jsonl``): how often the person pressed the left button,
overall and split by the screen side the demo was shown on. A person without bias picks left
about as often whichever side the demo is on only if they ignore the clips, and picks the demo's
side in both splits if they follow the demo; a person who picks left far more often than right
in both splits has a side bias. Across people: pairs answered by more than one person and how
often they agree. With ``--metrics`` (the run's ``metrics.jsonl``): the reward model's accuracy
on people's answers at each reward round, with the number of answers behind it. ``--png``
writes the same figures as a plot (needs matplotlib).
"""

from __future__ import annotations

import collections
import dataclasses
import json
from pathlib import Path
from typing import Any

from dip_core.store import LabelRecord, PreferenceStore
from labeler.viewlog import ViewLog, ViewRecord, views_path


@dataclasses.dataclass(frozen=True)
class PersonReport:
    """One labeler's figures."""

    labeler: str
    answers: int
    """Live human labels (skips included)."""
    skips: int
    undos: int
    seconds_per_answer: float | None
    reviewed_auto: int
    """Demo-vs-agent pairs this person answered left/right/equal."""
    agree_auto: float | None
    """Share of those where the answer was the auto label (the demo)."""
    left_share: float | None
    """Share of left presses among this person's left/right presses (view log)."""
    left_when_demo_left: float | None
    left_when_demo_right: float | None
    decided_views: int
    """Left/right presses in the view log behind the shares."""


def _share(hits: int, n: int) -> float | None:
    return hits / n if n else None


def person_reports(store: PreferenceStore, views: list[ViewRecord]) -> list[PersonReport]:
    """Figures per person, from the store's label history and the view log."""
    histories = store.histories()
    pairs = {p.id: p for p in store.pairs()}
    rows: dict[str, list[LabelRecord]] = collections.defaultdict(list)
    for history in histories.values():
        for h in history:
            if h.source == "human":
                rows[h.labeler].append(h)
    by_person_views: dict[str, list[ViewRecord]] = collections.defaultdict(list)
    for v in views:
        by_person_views[v.labeler].append(v)
    out = []
    for labeler in sorted(set(rows) | set(by_person_views)):
        live = [h for h in rows[labeler] if h.kind == "label" and not h.undone]
        times = [h.answered_at - h.shown_at for h in live if h.shown_at is not None]
        reviewed = [
            h
            for h in live
            if pairs[h.pair_id].kind == "auto" and h.choice in ("left", "right", "equal")
        ]
        agree = sum(h.choice == pairs[h.pair_id].auto_choice for h in reviewed)
        decided = [v for v in by_person_views[labeler] if v.choice_shown in ("left", "right")]
        demo_left = [v for v in decided if v.demo_shown == "left"]
        demo_right = [v for v in decided if v.demo_shown == "right"]

        def lefts(vs: list[ViewRecord]) -> int:
            return sum(v.choice_shown == "left" for v in vs)

        out.append(
            PersonReport(
                labeler=labeler,
                answers=len(live),
                skips=sum(h.choice == "skip" for h in live),
                undos=sum(h.kind == "undo" for h in rows[labeler]),
                seconds_per_answer=sum(times) / len(times) if times else None,
                reviewed_auto=len(reviewed),
                agree_auto=_share(agree, len(reviewed)),
                left_share=_share(lefts(decided), len(decided)),
                left_when_demo_left=_share(lefts(demo_left), len(demo_left)),
                left_when_demo_right=_share(lefts(demo_right), len(demo_right)),
                decided_views=len(decided),
            )
        )
    return out


def agreement_between_people(store: PreferenceStore) -> tuple[int, float | None]:
    """(pairs with live left/right/equal answers from 2+ people, share where all agree)."""
    shared = agreeing = 0
    for history in store.histories().values():
        answers: dict[str, str] = {}
        for h in history:
            if h.source == "human" and h.kind == "label" and not h.undone and h.choice != "skip":
                answers[h.labeler] = h.choice  # a person's newest answer
        if len(answers) >= 2:
            shared += 1
            agreeing += len(set(answers.values())) == 1
    return shared, _share(agreeing, shared)


def reward_rounds(metrics: Path) -> list[dict[str, Any]]:
    """Per reward round: step, accuracy on people's answers and how many answers it rests on."""
    rounds = []
    for line in metrics.read_text().splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if isinstance(row, dict) and "reward/round" in row:
            rounds.append(
                {
                    "round": row["reward/round"],
                    "step": row.get("step"),
                    "acc_human": row.get("reward/acc_human"),
                    "human_pairs": row.get("reward/human_pairs", 0),
                    "acc_human_holdout": row.get("reward/acc_human_holdout"),
                    "n_human_holdout": row.get("reward/n_human_holdout", 0),
                }
            )
    return rounds


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{v:.0%}"


def report_text(
    store_path: Path | str,
    people: list[PersonReport],
    shared: tuple[int, float | None],
    rounds,
) -> str:
    lines = [f"{store_path}: {len(people)} people", ""]
    lines.append(
        f"{'person':<16} {'answers':>7} {'skips':>5} {'undos':>5} {'s/answer':>8} "
        f"{'auto rev.':>9} {'agree':>6} {'left':>6} {'left|demo L':>11} {'left|demo R':>11}"
    )
    for p in people:
        pace = "-" if p.seconds_per_answer is None else f"{p.seconds_per_answer:.1f}"
        lines.append(
            f"{p.labeler:<16} {p.answers:>7} {p.skips:>5} {p.undos:>5} {pace:>8} "
            f"{p.reviewed_auto:>9} {_pct(p.agree_auto):>6} {_pct(p.left_share):>6} "
            f"{_pct(p.left_when_demo_left):>11} {_pct(p.left_when_demo_right):>11}"
        )
    lines += [
        "",
        "agree: share of reviewed demo-vs-agent pairs answered with the auto label (the demo);",
        "left: share of left presses among left/right presses on screen (view log); split by",
        "the side the demo was shown on. Near 100% / 0% in the splits follows the demo; high in",
        "both is a bias for the left side.",
        f"pairs answered by 2+ people: {shared[0]}, all agreeing: {_pct(shared[1])}",
    ]
    if rounds:
        lines += ["", f"{'round':>5} {'step':>7} {'acc on people':>13} {'answers':>7} "
                  f"{'held out':>8} {'n':>4}"]  # fmt: skip
        for r in rounds:
            lines.append(
                f"{r['round']:>5} {r['step'] or 0:>7} {_pct(r['acc_human']):>13} "
                f"{r['human_pairs']:>7} {_pct(r['acc_human_holdout']):>8} {r['n_human_holdout']:>4}"
            )
    return "\n".join(lines)


def write_png(path: Path, people: list[PersonReport], rounds: list[dict[str, Any]]) -> Path:
    """Answers and left share per person; the reward model's accuracy on people per round."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise ValueError("--png needs matplotlib: pip install matplotlib") from exc
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    names = [p.labeler for p in people]
    axes[0].bar(names, [p.answers for p in people], color="#4c6ef5")
    axes[0].set_title("answers per person (bar) and left share (dots)")
    axes[0].set_ylabel("live answers")
    twin = axes[0].twinx()
    twin.plot(names, [p.left_share if p.left_share is not None else float("nan") for p in people],
              "o", color="#e8590c")  # fmt: skip
    twin.set_ylim(0, 1)
    twin.set_ylabel("share of left presses")
    if rounds:
        steps = [r["step"] for r in rounds]
        acc = [r["acc_human"] if r["acc_human"] is not None else float("nan") for r in rounds]
        axes[1].plot(steps, acc, "o-", color="#2f9e44")
        axes[1].set_ylim(0, 1.05)
    axes[1].set_title("reward model accuracy on people's answers")
    axes[1].set_xlabel("env step (reward rounds)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def run_report(store_path: Path | str, metrics: Path | None = None, png: Path | None = None) -> str:
    """The report's text (and PNG); refuses a missing store or metrics file by name."""
    if metrics is not None and not metrics.is_file():
        raise FileNotFoundError(f"{metrics}: no metrics file here; pass the run's metrics.jsonl")
    with PreferenceStore.open(store_path, create=False) as store:
        views = ViewLog(views_path(store_path)).read()
        people = person_reports(store, views)
        shared = agreement_between_people(store)
        shown = store.path  # a URL without its password
    rounds = reward_rounds(metrics) if metrics is not None else []
    if png is not None:
        write_png(png, people, rounds)
    return report_text(shown, people, shared, rounds)
