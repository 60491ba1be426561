"""The whole pipeline on a second env family, through the command line as a user runs it:
MiniGrid DoorKey demos, autoencoder, every method, evaluation, the labeler's view, export."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dip_core.run.methods import METHODS
from dip_core.store import PreferenceStore

ENV = ["--env", "MiniGrid-DoorKey-6x6-v0", "--env-kwargs", '{"max_steps": 40}']
ROOT = Path(__file__).resolve().parents[1]


def cli(*args: str) -> str:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, "-m", "dip_core.cli", *args],
        capture_output=True, text=True, cwd=ROOT, env=env, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


@pytest.fixture(scope="module")
def assets(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("minigrid")
    demos, diverse, ae = root / "demos", root / "diverse", root / "ae"
    table = cli("demos", "record", *ENV, "--episodes", "6", "--out", str(demos))
    assert "success 6/6" in table, table
    cli(
        "pretrain-ae", *ENV, "--demos", str(demos), "--diverse", str(diverse),
        "--out", str(ae), "--steps", "40", "--diverse-worlds", "4",
    )  # fmt: skip
    return {"root": root, "demos": demos, "diverse": diverse, "ae": ae}


@pytest.mark.parametrize("name", list(METHODS))
def test_every_method_trains_and_evaluates_on_heldout_layouts(assets, name: str) -> None:
    run = assets["root"] / f"run-{name}"
    sets = {
        "demos": str(assets["demos"]), "diverse": str(assets["diverse"]),
        "encoder": str(assets["ae"]), "eval_episodes": 4, "eval_train_episodes": 2,
        "num_envs": 2, "vector": "sync", "learning_starts": 150, "bc_steps": 40,
        "dip.first_round_at": 200, "dip.reward_every": 200, "dip.pairs_per_round": 16,
        "sac.batch_size": 32,
    }  # fmt: skip
    args = [f"{k}={json.dumps(v)}" for k, v in sets.items()]
    out = cli(
        "train", *ENV, "--method", name, "--steps", "500", "--run-dir", str(run), "--quiet",
        *[a for kv in args for a in ("--set", kv)],
    )  # fmt: skip
    assert "of MiniGrid-DoorKey-6x6-v0" in out and "return" in out, out
    summary = json.loads((run / "summary.json").read_text())
    assert summary["task"]["env_id"] == "MiniGrid-DoorKey-6x6-v0"
    saved = json.loads((run / "config.json").read_text())
    assert saved["task"] == summary["task"] and saved["config"]["env"]["kwargs"] == {
        "max_steps": 40
    }
    held = summary["eval_heldout_sampled"]
    assert held["episodes"] == 4 and held["worlds"] == 4
    # MiniGrid's return is 1 - 0.9 * steps / limit on reaching the goal, else 0: between 0.1
    # and 1 for each episode that counts as a success, and 0 for the others
    assert 0.1 * held["success"] <= held["mean_return"] <= held["success"]
    assert held["mean_return"] <= held["max_return"] <= 1.0
    worlds = summary["worlds"]
    assert worlds["split_by"] == "content" and worlds["heldout_seeds"][0] == 1_000_000
    assert worlds["heldout_seeds"][1] > 1_000_099, (
        "DoorKey-6x6 repeats layouts: some were passed over"
    )
    shown = cli("eval", str(run), "--episodes", "2", "--split", "heldout", "--device", "cpu")
    assert "mean return" in shown and "reach 0.1" in shown and "stuck" in shown, shown
    assert 0 <= held["stuck"] <= held["episodes"]
    if METHODS[name].learns_reward:
        with PreferenceStore.open(run / "store.sqlite", create=False) as store:
            task = store.task()
            assert task is not None and task.action_names[2] == "forward"
            assert store.stats().pairs > 0
        exported = assets["root"] / "export"
        cli("export", str(run / "store.sqlite"), str(exported))
        info = json.loads((exported / "info.json").read_text())
        assert info["task"]["env_id"] == "MiniGrid-DoorKey-6x6-v0"
        cli("import", str(exported), str(assets["root"] / "copy.sqlite"))
        with PreferenceStore.open(assets["root"] / "copy.sqlite", create=False) as copy:
            assert copy.task() == task, "the task record survives export and import"
        from labeler.server import LabelerServer

        server = LabelerServer(run / "store.sqlite", port=0)
        server.start()
        try:
            assert "green goal" in server._ctx.question  # read from the store's task record
        finally:
            server.stop()
