"""Ray, on a real local instance (2 CPUs) for the module. Sweeps: a grid of tiny runs as tasks, a
restart that reuses the finished runs, a failing cell reported while the others finish, and the
benchmark's ``--ray`` table and last-line JSON through a driver that joins the instance at
``RAY_ADDRESS``. Envs in Ray actors (``vector="ray"``): the same steps and the same run as in
this process (``sync``), an env's error reported."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from functools import partial
from pathlib import Path

import numpy as np
import pytest
from test_trainer import _losses, assets, small_config  # noqa: F401  (assets: the module's fixture)

from dip_core.envs.treechop.env import ACTION_NAMES, TreeChopConfig
from dip_core.envs.vector import EnvBatch
from dip_core.run.config import TrainConfig
from dip_core.run.provenance import code_record
from dip_core.run.ray_init import RAY_MISSING, import_ray
from dip_core.run.sweep import run_on_ray, run_one
from dip_core.run.trainer import Trainer

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("sqil", "dip")
SEEDS = (0, 1)


@pytest.fixture(scope="module")
def ray_local():
    """One local Ray instance for the module (starting one takes seconds on two cores)."""
    ray = import_ray()
    ray.init(address="local", num_cpus=2, include_dashboard=False)
    yield ray
    ray.shutdown()


def _config(assets: dict[str, str], method: str, seed: int) -> TrainConfig:  # noqa: F811
    return small_config(assets, method=method, seed=seed, total_steps=400, learning_starts=150)


def _grid(assets: dict[str, str], out: Path, **cell_overrides) -> dict:  # noqa: F811
    """``<method>-s<seed>`` -> a call of ``run_one``; ``cell_overrides`` maps a cell's name to
    config fields that differ in that cell."""
    calls = {}
    for method in METHODS:
        for seed in SEEDS:
            name = f"{method}-s{seed}"
            cfg = _config(assets, method, seed).model_copy(update=cell_overrides.get(name, {}))
            calls[name] = partial(run_one, cfg, out / name, fresh=False, progress=False)
    return calls


def _stamps(out: Path) -> dict[str, tuple[int, int]]:
    """Each run's summary.json and metrics.jsonl modification times (ns)."""
    return {
        d.name: ((d / "summary.json").stat().st_mtime_ns, (d / "metrics.jsonl").stat().st_mtime_ns)
        for d in sorted(out.iterdir())
        if (d / "summary.json").is_file()
    }


@pytest.fixture(scope="module")
def first_sweep(ray_local, assets, tmp_path_factory):  # noqa: F811
    out = tmp_path_factory.mktemp("sweep")
    return out, run_on_ray(_grid(assets, out))


def test_grid_runs_as_ray_tasks(first_sweep) -> None:
    out, sweep = first_sweep
    names = [f"{m}-s{s}" for m in METHODS for s in SEEDS]
    assert sweep.errors == {}
    assert list(sweep.results) == names
    for name, summary in sweep.results.items():
        run = out / name
        assert summary == json.loads((run / "summary.json").read_text())
        assert summary["method"] == name.split("-")[0]
        assert summary["steps"] == 400
        assert summary["training_episodes"] > 0
        config = json.loads((run / "config.json").read_text())
        assert config["config"]["seed"] == int(name[-1])
    # Ray ran them in its worker processes, each in the folder named after its cell.
    assert {Path(s["run_dir"]).name for s in sweep.results.values()} == set(names)


def test_restart_reuses_finished_runs(first_sweep, assets) -> None:  # noqa: F811
    out, first = first_sweep
    before = _stamps(out)
    assert len(before) == 4
    again = run_on_ray(_grid(assets, out))
    assert again.errors == {}
    assert again.results == first.results
    assert _stamps(out) == before  # nothing was trained or rewritten


def test_a_run_made_by_other_code_is_trained_again(first_sweep, assets, tmp_path) -> None:  # noqa: F811
    out, first = first_sweep
    copy = tmp_path / "sqil-s0"
    shutil.copytree(out / "sqil-s0", copy)
    cfg = _config(assets, "sqil", 0)
    assert run_one(cfg, copy, fresh=False, progress=False) == first.results["sqil-s0"]
    saved = json.loads((copy / "config.json").read_text())
    assert saved["code"]["code_digest"] == code_record()["code_digest"]
    saved["code"]["code_digest"] = "0" * 32  # as if an older checkout had made it
    (copy / "config.json").write_text(json.dumps(saved))
    before = (copy / "summary.json").stat().st_mtime_ns
    again = run_one(cfg, copy, fresh=False, progress=False)
    assert (copy / "summary.json").stat().st_mtime_ns != before, "trained again, not reused"
    assert again["code"]["code_digest"] == code_record()["code_digest"] and again["steps"] == 400


def test_failing_cell_is_reported_and_the_others_finish(ray_local, assets, tmp_path) -> None:  # noqa: F811
    missing = tmp_path / "no-such-encoder"
    calls = _grid(assets, tmp_path, **{"dip-s1": {"encoder": str(missing)}})
    sweep = run_on_ray(calls)
    assert list(sweep.errors) == ["dip-s1"]
    assert "FileNotFoundError" in sweep.errors["dip-s1"]
    assert str(missing) in sweep.errors["dip-s1"]
    assert list(sweep.results) == ["sqil-s0", "sqil-s1", "dip-s0"]
    assert set(_stamps(tmp_path)) == {"sqil-s0", "sqil-s1", "dip-s0"}
    # Mended and restarted: the failed cell trains, the finished ones are reused as they are.
    before = _stamps(tmp_path)
    mended = run_on_ray(_grid(assets, tmp_path))
    assert mended.errors == {}
    assert list(mended.results) == ["sqil-s0", "sqil-s1", "dip-s0", "dip-s1"]
    after = _stamps(tmp_path)
    assert {k: after[k] for k in before} == before
    assert mended.results["dip-s1"]["steps"] == 400


def test_missing_ray_names_the_fix(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # what `import ray` meets without the extra
    with pytest.raises(ImportError, match=r'pip install -e "\.\[ray\]"'):
        import_ray()
    with pytest.raises(ImportError, match=r'pip install -e "\.\[ray\]"'):
        run_on_ray({})
    assert 'pip install -e ".[ray]"' in RAY_MISSING


def test_importing_dip_core_does_not_import_ray() -> None:
    code = (
        "import sys, dip_core, dip_core.run.sweep, dip_core.cli, dip_core.run.trainer\n"
        "dip_core.cli.build_parser()\n"
        "print(sorted(m for m in sys.modules if m == 'ray' or m.startswith('ray.')))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "[]"


def test_benchmark_on_the_cluster_at_ray_address(ray_local, first_sweep, assets, tmp_path) -> None:  # noqa: F811
    """``benchmarks/treechop.py --ray`` as a user runs it, joining the running instance through
    ``RAY_ADDRESS``. Its ``dip-s0`` folder holds a run of another config (seed 1's), so that
    cell fails in its Ray task: listed under the table and in the JSON, exit status 1, while
    ``sqil-s0`` trains and makes the table."""
    out = tmp_path / "bench"
    (out / "dip-s0").mkdir(parents=True)
    other = first_sweep[0] / "dip-s1" / "config.json"
    (out / "dip-s0" / "config.json").write_bytes(other.read_bytes())
    cfg = _config(assets, "dip", 0).model_dump(mode="json")
    keys = ("demos", "encoder", "ae", "num_envs", "vector", "learning_starts", "update_every",
            "checkpoint_every", "sac", "reward", "dip")  # fmt: skip
    sets = [a for k in keys for a in ("--set", f"{k}={json.dumps(cfg[k])}")]
    env_kwargs = {"train_worlds": cfg["env"]["train_worlds"],
                  "heldout_worlds": cfg["env"]["heldout_worlds"]}  # fmt: skip
    cmd = [sys.executable, str(ROOT / "benchmarks" / "treechop.py"), "--methods", "sqil,dip",
           "--seeds", "1", "--steps", "300", "--eval-episodes", "2", "--eval-train-episodes", "1",
           "--env-kwargs", json.dumps(env_kwargs), "--out", str(out), "--ray", *sets]  # fmt: skip
    env = os.environ | {"RAY_ADDRESS": ray_local.get_runtime_context().gcs_address}
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 1, proc.stderr[-3000:]
    lines = proc.stdout.strip().splitlines()
    payload = json.loads(lines[-1])
    assert payload["ray"] is True
    assert list(payload["results"]) == ["sqil"]
    assert payload["results"]["sqil"]["seeds"] == 1
    assert list(payload["failed"]) == ["dip-s0"]
    assert "holds a run with another config" in payload["failed"]["dip-s0"]
    assert any(line.startswith("SQIL ") for line in lines)  # its row of the table
    assert any(line.startswith("FAILED dip-s0: SystemExit:") for line in lines)
    assert "the Ray cluster at" in proc.stdout
    assert json.loads((out / "sqil-s0" / "summary.json").read_text())["steps"] == 300
    assert (out / "results.json").is_file()


def _trace(mode: str, workers: int, actions: np.ndarray) -> list[np.ndarray]:
    envs = EnvBatch(TreeChopConfig(max_steps=15), 4, mode, workers=workers)  # resets in 40 steps
    try:
        trace = [envs.reset(seed=11)]
        for a in actions:
            envs.step_async(a)
            s = envs.step_wait()
            trace += [s.next_obs, s.obs, s.terminated, s.truncated, s.task_reward, s.died]
    finally:
        envs.close()
    return trace


def test_ray_env_actors_match_in_process_stepping(ray_local) -> None:
    actions = np.random.default_rng(0).integers(0, len(ACTION_NAMES), (40, 4))
    sync = _trace("sync", 1, actions)
    ended = np.stack(sync[3::6]) | np.stack(sync[4::6])
    assert ended.sum() >= 8  # resets happened, in every env
    ray = _trace("ray", 3, actions)  # chunks of 2, 1 and 1 envs
    assert all(np.array_equal(x, y) for x, y in zip(sync, ray, strict=True))


def test_ray_env_actor_error_is_reported(ray_local) -> None:
    envs = EnvBatch(TreeChopConfig(), 2, "ray", workers=2)
    try:
        envs.reset(seed=0)
        envs.step_async(np.array([0, 99]))  # 99 is no action: the second actor's env raises
        with pytest.raises(RuntimeError, match=r"env actor 1 failed:(.|\n)*not in Discrete"):
            envs.step_wait()
    finally:
        envs.close()
    assert ray_local.is_initialized()  # a pool that found Ray running leaves it running


def test_a_run_with_ray_envs_matches_sync(ray_local, assets, tmp_path) -> None:  # noqa: F811
    """Same config and seed: the same losses, episodes and reward fits with the envs in Ray
    actors as in this process."""
    cfg = _config(assets, "dip", 0)
    for mode in ("sync", "ray"):
        Trainer(cfg.model_copy(update={"vector": mode}), tmp_path / mode, progress=False).train()
    sync, ray = _losses(tmp_path / "sync"), _losses(tmp_path / "ray")
    assert any("losses/qf" in r for r in sync) and any("reward/train_acc" in r for r in sync)
    assert sync == ray


def test_ray_envs_start_and_stop_ray_when_none_runs() -> None:
    """Outside a sweep (``dip-rl train --set vector=ray``) the pool starts a local instance and
    stops it on close."""
    code = (
        "import numpy as np, ray\n"
        "from dip_core.envs.treechop.env import TreeChopConfig\n"
        "from dip_core.envs.vector import EnvBatch\n"
        "envs = EnvBatch(TreeChopConfig(), 2, 'ray')\n"
        "obs = envs.reset(seed=0)\n"
        "envs.step_async(np.array([0, 1]))\n"
        "step = envs.step_wait()\n"
        "envs.close()\n"
        "print(obs.shape, step.obs.shape, ray.is_initialized())\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-1] == "(2, 64, 64, 3) (2, 64, 64, 3) False"
