"""The run configuration: one frozen pydantic model composed of each part's config.

Parsed once at the CLI, saved as ``config.json`` in the run folder, read back on ``--resume`` and by
``dip-rl eval``. Derived values are properties; nothing is written back at run time.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    field_validator,
    model_validator,
)

from dip_core.data.demos import write_atomic
from dip_core.encoding.autoencoder import AEConfig
from dip_core.envs import EnvConfig
from dip_core.envs.seeds import Split
from dip_core.envs.treechop.env import TreeChopConfig
from dip_core.learner.sac import SACConfig
from dip_core.registration import CRAFTER_IDS, TREECHOP_ID, WOODPICKAXE_ID
from dip_core.reward.model import PatchWindow, RewardConfig
from dip_core.reward.teacher import TeacherConfig
from dip_core.run import paths
from dip_core.run.devices import Device
from dip_core.run.methods import Method, method
from dip_core.run.provenance import code_record
from dip_core.versioned import read_versioned, validate

TREECHOP_REWARD_VIEW = (PatchWindow(rows=(2, 5), cols=(3, 6)),)
"""The reward model's view of a TreeChop frame (9x9 patches of 7 px): the 3x3 patches around the
player (row 3, column 4), no inventory. A per-step reward that reads an inventory count can pay
for holding a count: on one data seed the learned reward paid less in every state holding 3 logs
than in those holding 2, and the agent stopped at 2 and wandered (docs/design.md, "No counts in
the reward's view"). Chopping is in the view without the count: the tree faced and the ``do``.
The vitals were left out before for the same reason: they fall with time, so they tell a
15-step demo from a late agent step."""
WOOD_COUNT_PATCH = PatchWindow(rows=(7, 8), cols=(5, 6))
"""The inventory's wood count in a Crafter frame (row 7, column 5 of the 9x9 patches)."""
WOODPICKAXE_REWARD_VIEW = (
    PatchWindow(rows=(2, 5), cols=(3, 6)),
    WOOD_COUNT_PATCH,
    PatchWindow(rows=(8, 9), cols=(1, 2)),
)
"""The reward model's view of a WoodPickaxe frame: the 3x3 patches around the player (also the
cells where a table counts as nearby for crafting), the wood count (row 7, column 5) and the
inventory's wood-pickaxe patch (row 8, column 1: Crafter draws item ``i`` of its inventory at
row ``7 + i // 9``, column ``i % 9``, and the wood pickaxe is item 10). The chain's stages are
counts, so the count stays here, though TreeChop showed a count can be paid for holding."""
CRAFTER_REWARD_VIEWS = {TREECHOP_ID: TREECHOP_REWARD_VIEW, WOODPICKAXE_ID: WOODPICKAXE_REWARD_VIEW}
"""Each Crafter task's default reward view."""
TASK_DEFAULTS: dict[str, dict[str, Any]] = {
    WOODPICKAXE_ID: {"demo_fraction": 0.1, "update_every": 2, "sac": {"target_entropy_ratio": 0.3}},
}
"""Settings a task gets unless its config sets them (a group's fields one by one). WoodPickaxe,
where the learned reward paid the expert's play more per step than the policy's own, so the
shortfall was the learner's (DIP-RL, 100k steps, 3 data seeds, validation worlds; docs/woodpickaxe.md):

- ``sac.target_entropy_ratio`` 0.3 (0.3 x log 8 nats, not 0.5; a random ``place_table`` also
  spends wood the pickaxe needs): pickaxe made in 63% of episodes (greedy 64%) against 46%
  (54%), better on every seed. Not every task's: on TreeChop, MiniGrid MultiRoom and
  DoorKey-8x8 level, on SimpleCrossingS11N5 worse (77% against 83%).
- ``update_every`` 2 (twice the SAC updates per env step): 77% (75%) against 63% (64%), better
  on every seed, at about twice the training time. Not every task's: on TreeChop (20k steps)
  level, 3.59 logs (greedy 3.43) against 3.58 (3.28); on MiniGrid (40k steps) level or worse,
  DoorKey-8x8 93% (85%) against 95% (94%), SimpleCrossingS11N5 80% (71%) against 83% (73%)
  (docs/woodpickaxe.md, "Twice the updates, for WoodPickaxe only").
- ``demo_fraction`` 0.1 (a tenth of each SAC batch from the demos): 82% (81%) against 77% (75%),
  better on every seed sampled. Not every task's: TreeChop gained at 20k steps (3.76 logs
  against 3.58) but one data seed declined from 40k on (100k: 3.42 against 3.76); on MiniGrid
  (40k steps) DoorKey-8x8 92% (83%) against 95% (94%), SimpleCrossingS11N5 69% (47%) against
  83% (73%) (docs/design.md, "The slow seed is its demos")."""
INVENTORY_REWARD_VIEW = (
    PatchWindow(rows=(2, 5), cols=(3, 6)),
    PatchWindow(rows=(7, 9), cols=(0, 9)),
)
"""The earlier view (both inventory rows, vitals included): the fixed-world table's setting."""
CONFIG_NAME = "config.json"
CONFIG_SCHEMA_VERSION = 1


class DipConfig(BaseModel):
    """Settings of DIP-RL's preference loop (reward rounds and what people are shown)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    segment_length: int | Literal["auto"] = "auto"
    """Steps per preference segment; ``"auto"``: 10, or fewer where demos are short (see
    :func:`dip_core.reward.schedule.auto_segment_length`). A segment lies within one episode.
    On procedural TreeChop worlds the expert needs a median 15 steps: with 20 (BASALT 2021
    NotYourRL) only 8 of 25 demos were long enough to give a demo segment; with 10 all are. On
    MiniGrid MultiRoom-N2-S4 it needs a median 8, and 10 left 17 of 25 demos out."""

    @field_validator("segment_length")
    @classmethod
    def _segment_length_at_least_two(cls, v: int | str) -> int | str:
        if isinstance(v, int) and v < 2:
            raise ValueError('a segment needs at least 2 steps (or "auto")')
        return v

    reward_every: int = Field(2500, ge=100)
    """Env steps between reward rounds (auto-label new pairs, retrain from the store)."""
    reward_every_growth: float = Field(1.0, ge=1.0)
    """Each gap between reward rounds is this many times the one before (PEBBLE-style: the
    reward settles as training goes on). 1: every ``reward_every`` steps."""
    first_round_at: int = Field(1000, ge=1)
    """Env step of the first reward round (the reward is 0 before it)."""
    pairs_per_round: int = Field(256, ge=1)
    """New demo-vs-agent auto pairs (embeddings only) per round."""
    review_pairs_per_round: int = Field(8, ge=0)
    """Extra auto pairs per round with clips, which people can review in the labeler."""
    queries_per_round: int = Field(4, ge=0)
    """Agent-vs-agent pairs per round with clips, for people or the teacher only."""
    clip_pool: int = Field(64, ge=2)
    """Recent agent segments kept with frames (one cut from each finished episode)."""
    human_weight: float = Field(1.0, gt=0)
    """Weight of a human (or teacher) label in the reward loss, relative to an auto label."""
    refit_answers: int = Field(0, ge=0)
    """Refit the reward model between rounds once this many new answers of people (or the
    teacher) have arrived since the last fit, so they reach the agent without waiting for the
    next round (at most every 500 env steps, and not when a round is that close; a refit adds
    no pairs and is no round). 0: answers wait for the next round."""
    clip_cap_mb: float = Field(256.0, gt=0)
    """Cap on the store's clip bytes (oldest clips not referenced by people are evicted)."""
    auto_confidence: float = Field(1.0, gt=0.5, le=1)
    """P(demo segment preferred) that an auto label trains on; the paper: 1. Below 1 (soft
    labels) the model stops pushing a pair apart once it ranks it with that confidence."""
    catch_up_ties: bool = False
    """Train on an auto pair as a tie (0.5) while the model, before its refit, already rates
    the agent segment at or above the demo segment: once the agent acts like the demos, the
    model need not separate them on spurious cues. Off: the paper's rule."""
    pairing: Literal["random", "same_step"] = "random"
    """How an auto pair's agent segment is drawn. ``random``: any stored window (the paper).
    ``same_step``: one that starts at the same step of its episode as the demo segment (the
    nearest stored step when none does), so both sides are at the same point of an episode and
    the label says who got further in the same time."""
    stopping_holdout: Literal["pairs", "episodes"] = "pairs"
    """What the reward fit's early stopping is scored on (never trained on, the same every
    round). ``pairs``: a hash of the pair id, so its demo windows are also training windows
    (25 demos hold a few hundred distinct windows) and its accuracy stays ~1.0. ``episodes``:
    whole demo episodes and replay ranges (a hash of their names, apart from the diagnostics'),
    so stopping fires once the fit memorises the training demos."""
    reward_ema: float = Field(0.0, ge=0, lt=1)
    """Share of the previous reward kept at each round: the agent's reward is an exponential
    moving average of the fitted models' parameters (the fit itself warm-starts from its own
    last parameters). 0: the agent gets each round's fit as it is (the paper, PEBBLE)."""
    prior_from_reviews: float = Field(20.0, ge=0)
    """How people's reviews of demo-vs-agent pairs move the auto labels' positive-unlabelled
    prior (``reward.pu_prior``, the share of agent segments taken to be as good as a demo):
    each round the prior is the mean of ``reward.pu_prior``, counted as this many reviews, and
    the reviews themselves (1 where a person said the agent's side was as good or better, 0
    where the demo's was). So a person who finds the agent caught up in half of the pairs they
    review moves every auto label, not only the ones they answered. 0: the prior stays fixed."""
    fit_threads: int = Field(1, ge=1)
    """Torch threads of the reward fit (the envs are idle meanwhile). 2 saved 0.3 s of a 1.3 s
    fit on an idle 2-core machine, but with another process busy the fit took 9-17 s: OpenMP
    threads spin waiting for one that was pre-empted. Started with ``GOMP_SPINCOUNT=3000`` in
    the environment (torch's OpenMP reads it at import) the busy case took 2.1 s and the idle
    one kept its gain, yet inside training runs 2 threads did not shorten the fits reliably
    (docs/design.md), so 1 stays the default."""


class TrainConfig(BaseModel):
    """Everything a training run needs; saved as the run's ``config.json``."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    method: str = "dip"
    """A method of :mod:`dip_core.run.methods`: dip (DIP-RL), sqil (demo 1 / agent 0), sac (task
    reward: the only one that sees it) or bc."""
    seed: int = 0
    total_steps: int = Field(20_000, ge=1)
    """Env steps of training (BC: gradient steps are ``bc_steps`` instead). 20k is a choice for
    time: on procedural TreeChop DIP-RL's score does not fall from 20k to 100k steps, and 20k
    train in under two minutes on 2 cores (docs/design.md, "Run length")."""
    num_envs: int = Field(8, ge=1)
    """Envs stepped together in this process (batched encoder and policy calls)."""
    vector: Literal["sync", "async", "ray"] = "async"
    """async: envs step in a worker process (``env_workers`` of them) while this process runs
    SAC updates; ray: the same in Ray actors (``pip install -e ".[ray]"``); sync: in this
    process (same results for the same seed in every mode)."""
    env_workers: int = Field(1, ge=1)
    """async / ray: worker processes / actors the envs are split over (each steps its share in
    turn). One keeps
    the envs on one core and the learner on the other of a 2-core machine; raise it with the
    number of cores."""
    env: EnvConfig = TreeChopConfig()
    """The task's env: TreeChop's settings, WoodPickaxe's (``{"id": "dip_core/WoodPickaxe-v0",
    ...}``), or ``{"id": ..., "kwargs": ...}`` for any Gymnasium env (``dip_core.envs``)."""
    demos: str = paths.TREECHOP_DEMOS
    """Demonstration dataset folder (recorded with the defaults when missing). Other envs:
    ``datasets/<env>/demos`` unless set."""
    diverse: str = paths.TREECHOP_DIVERSE
    """Diverse frames for the autoencoder (recorded when missing). Other envs:
    ``datasets/<env>/diverse`` unless set."""
    encoder: str = paths.TREECHOP_ENCODER
    """Pre-trained autoencoder folder (trained with ``ae`` when missing). Other envs:
    ``runs/autoencoder-<env>`` unless set."""
    ae: AEConfig = AEConfig()
    """Autoencoder settings used when it has to be trained."""
    demo_fraction: float = Field(0.25, ge=0, le=1)
    """Share of demo transitions in each SAC batch (the SAC baseline uses none). 0.25, not 0.5:
    on procedural TreeChop (20k steps, 3 seeds) DIP-RL's held-out logs went 3.34 -> 3.50 and
    its greedy policy's 2.50 -> 2.89; the fixed-world table keeps 0.5. WoodPickaxe takes 0.1
    (``TASK_DEFAULTS``)."""
    learning_starts: int = Field(1000, ge=0)
    """Env steps of uniform random play before the policy acts and updates begin."""
    update_every: int = Field(4, ge=1)
    """Env steps (summed over envs) per SAC update. WoodPickaxe's default is 2
    (``TASK_DEFAULTS``)."""
    bootstrap_terminal: bool = True
    """Imitation methods (dip, sqil): bootstrap through the 4-log termination, so a positive
    imitation reward does not teach the agent to avoid finishing. The SAC baseline always
    treats termination as terminal."""
    death: Literal["bootstrap", "absorbing"] = "bootstrap"
    """Imitation methods with ``bootstrap_terminal``: what an episode that ended in the agent's
    death (the env's ``info["died"]``; TreeChop: health 0) leads to. ``bootstrap``: like any
    termination, the target bootstraps through it. ``absorbing``: an absorbing state paying the
    batch's lowest reward forever (``mixing.through_terminal``), so dying never pays."""
    changed_flag: bool = True
    """Append one input dim, 1.0 where the step changed the frame's embedding (and at an
    episode's first step), for the agent and the reward model alike (``dip_core.encoding.step_encoder``):
    a memoryless greedy policy otherwise repeats an action that changes nothing. With
    ``previous_action`` (TreeChop, 20k steps, 3 seeds, held-out worlds; docs/design.md): DIP-RL
    sampled 3.43 -> 3.68 logs, greedy 2.66 -> 3.58; the flag alone: 3.53, greedy 3.00. The
    fixed-world table keeps both off."""
    previous_action: bool = True
    """Append a one-hot of the action that led to each frame (zeros at an episode's first step)
    to the embedding the agent and the reward model read (``dip_core.encoding.step_encoder``)."""
    revisits: bool = True
    """Append how often the episode showed this frame before (``dip_core.encoding.step_encoder``),
    for the agent and the reward model alike: a memoryless greedy policy that goes round a loop
    of one or two states (forward into a wall, left-right-left) sees the count climb. DIP-RL,
    3 data seeds, validation (docs/design.md, "Going round in circles"): DoorKey-8x8 success
    91% -> 95% sampled, 34% -> 94% greedy; TreeChop 20k steps 3.43 -> 3.55 logs, greedy 2.62 ->
    3.29. The fixed-world table keeps it off."""
    bc_steps: int = Field(5000, ge=1)
    """BC: actor gradient steps on the demos."""
    checkpoint_every: int = Field(10_000, ge=100)
    """Env steps between checkpoints (and at the end)."""
    checkpoint_seconds: float = Field(120.0, gt=0)
    """Also checkpoint when this many seconds passed since the last one, so a killed run loses
    at most about this much work whatever its step count (a checkpoint of a 20k-step run is
    ~40 MB and takes well under a second)."""
    eval_episodes: int = Field(100, ge=0)
    """Final evaluation on held-out worlds: episodes of each kind (sampled, greedy); episode ``i``
    plays held-out world ``i`` (100: each of the 100 held-out worlds once)."""
    eval_train_episodes: int = Field(20, ge=0)
    """Final evaluation on training worlds: episodes of each kind (sampled, greedy)."""
    eval_validation_episodes: int = Field(0, ge=0)
    """Final evaluation on validation worlds (episode ``i`` plays validation world ``i``): what
    a sweep that tunes settings reads, so the held-out worlds are not tuned on."""
    threads: int = Field(1, ge=1)
    """Torch CPU threads."""
    device: Device = "auto"
    """Where the encoder, SAC, the evaluation and the autoencoder's pre-training compute:
    ``cpu``, ``cuda``, or ``auto`` (CUDA when this torch has a device). The reward model's fit
    stays on the CPU. Results on CPU do not depend on this setting."""
    sac: SACConfig = SACConfig(hidden=128, gamma=0.95, value_clip=True)
    """Discrete SAC; 128 hidden units (not 256) cost a third per update on a CPU core (256 gave
    the same 2.74 held-out logs). Discount 0.95, not 0.99: on procedural worlds SAC with the task
    reward declined after 16k steps at 0.99 (held-out 2.74 at 40k) and kept improving at 0.95
    (3.69), one seed each; the fixed-world table keeps 0.99. Values clipped to what the rewards
    allow (``value_clip``): without it a 100k-step WoodPickaxe DIP-RL run's critic diverged
    (held-out success 0%; with it 39% sampled, 47% greedy, seed 0)."""
    reward: RewardConfig = RewardConfig(
        reward_l2=1.0,
        hidden=128,
        max_iters=100,
        eval_every=25,
        patience=2,
        view=TREECHOP_REWARD_VIEW,
        pu_prior=0.5,
    )
    """Reward model; fewer iterations than a from-scratch fit, since each round warm-starts
    (patience 2 of 4 checks, so early stopping can fire). It sees the 3x3 patches around the
    player, no inventory (``TREECHOP_REWARD_VIEW``). Auto labels are positive-unlabelled
    (``pu_prior=0.5``): with "demo better" on every auto pair the reward kept pushing the agent's
    successes below the demos and the policy declined with training (TreeChop, 100k steps,
    validation worlds, 3 seeds; docs/design.md, "A reward that lets the agent catch up")."""
    dip: DipConfig = DipConfig()
    teacher: TeacherConfig | None = None
    """A simulated teacher answering agent-vs-agent queries from the task reward (``dip`` only;
    off by default: labels are automatic, plus whatever people give in the web UI)."""
    teacher_every: int = Field(250, ge=1)
    """Env steps between the teacher's turns (it answers what its rate allows so far)."""

    @model_validator(mode="before")
    @classmethod
    def _defaults(cls, data: Any) -> Any:
        """Fill what a partial config leaves out: a group given in part (``--set sac.lr=...``)
        keeps this config's defaults for its other fields, and an env other than TreeChop gets
        its own dataset folders and, unless set, its reward view (another Crafter task: its own,
        ``CRAFTER_REWARD_VIEWS``; any other env: the whole frame), its own settings
        (``TASK_DEFAULTS``) and its family's autoencoder patch size (Crafter tasks keep
        TreeChop's)."""
        if not isinstance(data, dict):
            return data
        data = dict(data)
        env = data.get("env")
        env_id = env.get("id", TREECHOP_ID) if isinstance(env, dict) else getattr(env, "id", None)
        if env_id is not None and env_id != TREECHOP_ID:
            crafter = env_id in CRAFTER_IDS
            view = "full" if crafter else _frame_view(env)
            for key, folder in paths.env_folders(env_id, view).items():
                data.setdefault(key, folder)
            if isinstance(data.get("reward", {}), dict):
                own = CRAFTER_REWARD_VIEWS[env_id] if crafter else None
                data["reward"] = {"view": own, **data.get("reward", {})}
            for key, own in TASK_DEFAULTS.get(env_id, {}).items():
                if not isinstance(own, dict):
                    data.setdefault(key, own)
                elif isinstance(data.get(key, {}), dict):
                    data[key] = {**own, **data.get(key, {})}
            if not crafter and isinstance(data.get("ae", {}), dict) and isinstance(env, dict):
                data["ae"] = {"patch_size": _patch_size(env), **data.get("ae", {})}
        for name, field in cls.model_fields.items():
            default, given = field.default, data.get(name)
            if isinstance(default, BaseModel) and isinstance(given, dict):
                if name == "env" and env_id != getattr(default, "id", None):
                    continue
                data[name] = {**default.model_dump(), **given}
        return data

    @field_validator("method")
    @classmethod
    def _known_method(cls, name: str) -> str:
        method(name)  # a clear error naming the known methods
        return name

    @property
    def algo(self) -> Method:
        """The method's record (what it learns from)."""
        return method(self.method)

    @property
    def uses_demos(self) -> bool:
        return self.algo.uses_demos

    def episodes_for(self, split: Split) -> int:
        """Final-evaluation episodes of each kind on ``split``'s worlds."""
        return {
            "heldout": self.eval_episodes,
            "validation": self.eval_validation_episodes,
            "train": self.eval_train_episodes,
        }[split]

    @property
    def effective_demo_fraction(self) -> float:
        return self.demo_fraction if self.algo.mixes_demos else 0.0


def _frame_view(env: Any) -> str:
    """The frames an env config gets (``full`` or ``agent``; its family's default if unset)."""
    from dip_core.envs.gym_env import GymEnvConfig

    cfg = env if isinstance(env, GymEnvConfig) else GymEnvConfig.model_validate(env)
    return cfg.frame_view


def _patch_size(env: dict[str, Any]) -> int:
    """The autoencoder patch side that suits ``env``'s frames (its family's choice)."""
    from dip_core.envs.gym_env import GymEnvConfig

    return GymEnvConfig.model_validate(env).patch_size()


def save_config(cfg: TrainConfig, run_dir: Path) -> Path:
    path = run_dir / CONFIG_NAME
    payload = {
        "schema_version": CONFIG_SCHEMA_VERSION,
        "config": cfg.model_dump(mode="json"),
        # The task record, for readers that know nothing of envs (derived: not read back).
        "task": cfg.env.task().model_dump(mode="json"),
        # The code that made the run (a sweep reuses a run only when the same code made it).
        "code": code_record(),
    }
    write_atomic(path, json.dumps(payload, indent=2))
    return path


def saved_code(run_dir: str | Path) -> dict[str, Any] | None:
    """The ``code`` record a run's ``config.json`` keeps (None: written before it existed)."""
    try:
        payload = json.loads((Path(run_dir) / CONFIG_NAME).read_text())
    except (OSError, ValueError):
        return None
    code = payload.get("code") if isinstance(payload, dict) else None
    return code if isinstance(code, dict) else None


def load_config(run_dir: str | Path) -> TrainConfig:
    """Read a run's ``config.json``; errors name the file and field."""
    path = Path(run_dir) / CONFIG_NAME
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not a run folder (no {CONFIG_NAME})")
    fix = "restore the file or start a new run"
    payload, _ = read_versioned(path, (CONFIG_SCHEMA_VERSION,), fix=fix)
    data = payload.get("config")
    if isinstance(data, dict):
        # Runs saved before the step inputs existed read frames only (their nets' input size).
        data = {"changed_flag": False, "previous_action": False} | data
        # Runs saved before the revisit input had none.
        data = {"revisits": False} | data
        # Runs saved before positive-unlabelled auto labels trained on "demo better" alone.
        if isinstance(data.get("reward"), dict):
            data["reward"] = {"pu_prior": 0.0} | data["reward"]
        # Runs saved before value clipping bootstrapped unclipped values.
        if isinstance(data.get("sac"), dict):
            data["sac"] = {"value_clip": False} | data["sac"]
    return validate(TrainConfig, data, path, where="config")
