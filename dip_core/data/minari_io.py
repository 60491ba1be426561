"""Import Minari datasets as demos (and what export shares: :mod:`dip_core.data.minari_export`).

`Minari <https://minari.farama.org>`_ is Farama's format for offline-RL datasets: a folder
``<root>/<namespace>/<name>-v<N>/data/`` holding ``metadata.json`` (spaces, env spec, authors, ...)
and the episodes (HDF5 by default), where ``<root>`` is ``$MINARI_DATASETS_PATH`` or
``~/.minari/datasets``. A Minari episode of T steps holds T+1 observations, T actions, rewards,
terminations and truncations, so it maps one to one onto our :class:`~dip_core.data.demos.Episode` as
long as the observations are RGB images and the actions are discrete.

Only local datasets are read (``minari.load_dataset(id)`` with ``download=False``): nothing is
fetched at run time. ``minari`` is an optional dependency, imported inside the functions, so the
rest of dip-rl works without it.

Export writes raw (lossless) image arrays: this Minari build JPEG-encodes image observations of
32x32 and larger by default, which would change the frames. Our manifest's env id, settings, kind
and action names go into the Minari dataset metadata (key ``dip_rl``) and are restored on import,
so a dataset survives export -> import unchanged (episodes are re-labelled ``minari-import``;
a run checks such demos against its env settings and worlds as it checks recorded ones, since
their settings and world seeds came back with them).
Importing a dataset that Minari stored as JPEG gives the decoded (lossy) frames; a warning says so.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from tqdm import tqdm

from dip_core.data.demos import (
    MANIFEST_NAME,
    DatasetError,
    DemoWriter,
    Episode,
    EpisodeEntry,
    replacing_folder,
)

log = logging.getLogger(__name__)

INSTALL_HINT = "pip install 'dip-rl[minari]'"
IMPORT_SOURCE = "minari-import"
METADATA_KEY = "dip_rl"
"""Key of our manifest's fields in an exported dataset's Minari metadata."""
IMAGE_KEYS = ("image", "pixels", "rgb")
"""Preferred keys, in order, when a Dict observation space holds several image fields."""
_ENV_VAR = "MINARI_DATASETS_PATH"
# Minari's rule (minari.dataset.minari_dataset.DATASET_ID_RE) with the version made mandatory:
# Minari's own regex marks it optional, but then fails on int(None) when parsing.
_DATASET_ID_RE = re.compile(
    r"^(?:(?P<namespace>[-_\w][-_\w/]*[-_\w]+)/)?(?P<name>[-_\w]+?)-v(?P<version>\d+)$"
)


class MinariNotInstalledError(ImportError, ValueError):
    """The optional ``minari`` package (or its HDF5 backend) is missing.

    Also a ``ValueError`` so the CLI prints it as a one-line ``error:`` with the install hint."""


def validate_dataset_id(dataset_id: str) -> str:
    """Return ``dataset_id`` if it follows Minari's naming rule ``(namespace/)name-vN``.

    Checked before anything is read or written, so a typo gives a clear message instead of a
    Minari traceback (or a dataset nobody can load)."""
    if not isinstance(dataset_id, str) or not _DATASET_ID_RE.fullmatch(dataset_id):
        raise ValueError(
            f"{dataset_id!r} is not a valid Minari dataset id: ids are (namespace/)name-vN with"
            " a version number, letters, digits, '-' and '_' only (a namespace has at least 2"
            " characters), e.g. 'dip-rl/treechop-expert-v0'"
        )
    return dataset_id


def _minari() -> Any:
    try:
        import minari
    except ImportError as exc:
        raise MinariNotInstalledError(
            f"Minari support needs the optional minari package ({exc}): {INSTALL_HINT}"
        ) from exc
    return minari


@contextlib.contextmanager
def _datasets_path(root: Path | None) -> Iterator[None]:
    """Point Minari at ``root`` (``MINARI_DATASETS_PATH``) for the block, then restore it."""
    if root is None:
        yield
        return
    old = os.environ.get(_ENV_VAR)
    os.environ[_ENV_VAR] = str(Path(root).expanduser().absolute())
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(_ENV_VAR, None)
        else:
            os.environ[_ENV_VAR] = old


@contextlib.contextmanager
def _minari_errors() -> Iterator[None]:
    """Turn a missing storage backend (h5py, pyarrow) into the install hint."""
    try:
        yield
    except ImportError as exc:
        if isinstance(exc, MinariNotInstalledError):
            raise
        raise MinariNotInstalledError(f"{exc}; install with {INSTALL_HINT}") from exc


# --------------------------------------------------------------------------------------- import


def _is_image(space: Any) -> bool:
    import gymnasium as gym

    return (
        isinstance(space, gym.spaces.Box)
        and space.dtype == np.uint8
        and len(space.shape) == 3
        and space.shape[-1] == 3
    )


def _image_key(space: Any, dataset_id: str, image_key: str | None) -> str | None:
    """Where the frames are: ``None`` if the observation is the image, else its Dict key."""
    import gymnasium as gym

    if image_key is None and _is_image(space):
        return None
    if isinstance(space, gym.spaces.Dict):
        images = [k for k, sub in space.spaces.items() if _is_image(sub)]
        if image_key is not None:
            if image_key in images:
                return image_key
            raise DatasetError(
                f"Minari dataset {dataset_id!r}: field 'observation_space[{image_key!r}]' is"
                f" {space.spaces.get(image_key, '<missing>')}, expected an (H, W, 3) uint8 Box;"
                f" image fields of this dataset: {images or 'none'}"
            )
        if len(images) == 1:
            return images[0]
        preferred = [k for k in IMAGE_KEYS if k in images]
        if preferred:
            return preferred[0]
        if images:
            raise DatasetError(
                f"Minari dataset {dataset_id!r}: field 'observation_space' has several image"
                f" keys {images}; pick one with image_key= (CLI: --image-key)"
            )
    elif image_key is not None:
        raise DatasetError(
            f"Minari dataset {dataset_id!r}: field 'observation_space' is {space}, not a Dict;"
            " drop image_key (--image-key)"
        )
    raise DatasetError(
        f"Minari dataset {dataset_id!r}: field 'observation_space' is {space}; expected RGB"
        " images (H, W, 3) uint8, as a Box or as one key of a Dict space (e.g. 'image')."
        " Fix: record the dataset with image observations (e.g. wrap the env in"
        " gymnasium.wrappers.AddRenderObservation(render_only=True)) and import that one"
    )


def _action_count(space: Any, dataset_id: str) -> tuple[int, int]:
    """``(n, start)`` of a Discrete action space; anything else is refused."""
    import gymnasium as gym

    if not isinstance(space, gym.spaces.Discrete):
        raise DatasetError(
            f"Minari dataset {dataset_id!r}: field 'action_space' is {space}; dip-rl needs"
            " Discrete(n) actions. Fix: record the dataset with a discrete action space"
            " (e.g. a discretising action wrapper) and import that one"
        )
    return int(space.n), int(space.start)


def _open_source(source: str | Path) -> tuple[Any, str, Path]:
    """The :class:`minari.MinariDataset` for a local id or dataset folder, its id and its
    ``data`` folder."""
    minari = _minari()
    from minari.storage import get_dataset_path

    path = Path(source).expanduser()
    if path.exists():
        data = path / "data" if (path / "data" / "metadata.json").is_file() else path
        if not (data / "metadata.json").is_file():
            raise DatasetError(
                f"{path}: not a Minari dataset folder (no data/metadata.json); pass a local"
                " dataset id (namespace/name-vN) or the folder that holds data/"
            )
        dataset_id: str | None = None
    else:
        dataset_id = validate_dataset_id(str(source))
        data = get_dataset_path(dataset_id) / "data"
        if not data.is_dir():
            raise FileNotFoundError(
                f"Minari dataset {dataset_id!r} is not in the local Minari root"
                f" {get_dataset_path()} (nothing is downloaded): set {_ENV_VAR} to the folder"
                f" that holds it, pass the dataset folder, or fetch it first with"
                f" `minari download {dataset_id}`"
            )
    raw = _read_metadata(data / "metadata.json", dataset_id or str(path))
    name = dataset_id or str(raw.get("dataset_id", path))
    for field in ("observation_space", "action_space"):
        if field not in raw:
            # Minari would then build the live env to find the space; we never do that.
            raise DatasetError(
                f"Minari dataset {name!r}: field {field!r} is missing from {data / 'metadata.json'};"
                " re-create the dataset with Minari >= 0.4, which records the spaces"
            )
    try:
        with _minari_errors(), _unreadable(name, data):
            if dataset_id is not None:
                dataset = minari.load_dataset(dataset_id, download=False)
            else:
                dataset = minari.MinariDataset(data)
    except (ValueError, KeyError, TypeError) as exc:
        if isinstance(exc, MinariNotInstalledError | DatasetError):
            raise
        raise DatasetError(f"Minari dataset {name!r} at {data}: unreadable ({exc})") from exc
    return dataset, str(dataset.id), data


def _read_metadata(path: Path, name: str) -> dict[str, Any]:
    """A Minari dataset's ``metadata.json`` as a dict; a damaged file is named in one line."""
    fix = "the dataset is damaged: copy it again, or re-create it with Minari"
    try:
        raw = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{path}: not UTF-8 text (byte {exc.start}); {fix}") from None
    except json.JSONDecodeError as exc:
        raise DatasetError(
            f"{path}: not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno}); {fix}"
        ) from None
    except OSError as exc:
        raise DatasetError(f"{path}: cannot be read ({exc.strerror or exc}); {fix}") from None
    if not isinstance(raw, dict):
        raise DatasetError(
            f"{path}: holds a JSON {type(raw).__name__}, expected the object Minari writes"
            f" (Minari dataset {name!r}); {fix}"
        )
    return raw


@contextlib.contextmanager
def _unreadable(name: str, data: Path) -> Iterator[None]:
    """Turn an episode file that HDF5 (or Arrow) cannot read (truncated, random bytes, empty)
    into one line naming the dataset's files."""
    try:
        yield
    except OSError as exc:
        files = sorted(p.name for p in data.iterdir() if p.name != "metadata.json")
        reason = _first_line(exc).removeprefix("Unable to synchronously open file ")
        raise DatasetError(
            f"Minari dataset {name!r} at {data}: its episode data ({', '.join(files) or 'none'})"
            f" cannot be read ({reason}); the file is damaged or incomplete: copy the dataset"
            " again, or re-create it with Minari"
        ) from None


def _first_line(exc: BaseException) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


def _episodes(dataset: Any, name: str, data: Path) -> Iterator[Any]:
    """The dataset's episodes, read one at a time; a damaged file is one line (see
    :func:`_unreadable`), not a traceback halfway through."""
    episodes = iter(dataset.iterate_episodes())
    while True:
        with _unreadable(name, data):
            try:
                episode = next(episodes)
            except StopIteration:
                return
        yield episode


def _exported_fields(metadata: dict[str, Any], dataset_id: str) -> dict[str, Any] | None:
    """Our manifest fields stored by :func:`export_minari`, checked; ``None`` if absent."""
    fields = metadata.get(METADATA_KEY)
    if fields is None:
        return None
    ok = (
        isinstance(fields, dict)
        and isinstance(fields.get("env_id"), str)
        and isinstance(fields.get("env_config"), dict)
        and fields.get("kind") in ("task", "diverse")
        and isinstance(fields.get("action_names"), list)
        and all(isinstance(a, str) for a in fields["action_names"])
    )
    if not ok:
        raise DatasetError(
            f"Minari dataset {dataset_id!r}: field 'metadata.{METADATA_KEY}' is malformed"
            f" ({fields!r}); expected env_id, env_config, kind and action_names as written by"
            " dip-rl demos export-minari"
        )
    return fields


def _check_action_names(names: Sequence[str], n: int, where: str) -> tuple[str, ...]:
    names = tuple(names)
    if len(names) != n or len(set(names)) != n or not all(isinstance(a, str) and a for a in names):
        raise ValueError(
            f"{where}: action_names {list(names)} must be {n} distinct non-empty names, one per"
            f" action of Discrete({n})"
        )
    return names


def _convert(
    ep: Any, dataset_id: str, key: str | None, n: int, start: int, shape: tuple[int, ...]
) -> Episode:
    """One Minari episode as an :class:`Episode`, refused with the field named if it does not fit."""
    where = f"Minari dataset {dataset_id!r}, episode {ep.id}"
    obs = ep.observations[key] if key is not None else ep.observations
    frames = np.asarray(obs)
    if frames.dtype != np.uint8 or frames.shape[1:] != shape:
        raise DatasetError(
            f"{where}: field 'observations' is {frames.shape} {frames.dtype}, expected"
            f" (T+1, {', '.join(map(str, shape))}) uint8 as the observation space says"
        )
    actions = np.asarray(ep.actions)
    if actions.ndim == 2 and actions.shape[1] == 1:
        actions = actions[:, 0]
    if actions.ndim != 1 or not np.issubdtype(actions.dtype, np.integer):
        raise DatasetError(
            f"{where}: field 'actions' is {actions.shape} {actions.dtype}, expected (T,) integers"
        )
    actions = actions.astype(np.int64) - start
    if len(actions) and (actions.min() < 0 or actions.max() >= n):
        raise DatasetError(
            f"{where}: field 'actions' has values outside Discrete({n}, start={start})"
            f" (min {actions.min() + start}, max {actions.max() + start})"
        )
    rewards = np.asarray(ep.rewards, dtype=np.float64)
    term = np.asarray(ep.terminations, dtype=bool)
    trunc = np.asarray(ep.truncations, dtype=bool)
    t = len(actions)
    if t < 1 or len(frames) != t + 1 or not rewards.shape == term.shape == trunc.shape == (t,):
        raise DatasetError(
            f"{where}: lengths are observations {len(frames)}, actions {t}, rewards"
            f" {rewards.shape}, terminations {term.shape}, truncations {trunc.shape};"
            " expected T+1, T (T >= 1), T, T, T"
        )
    if not np.isfinite(rewards).all():
        raise DatasetError(f"{where}: field 'rewards' holds NaN or infinite values")
    if term[:-1].any() or trunc[:-1].any():
        raise DatasetError(
            f"{where}: fields 'terminations'/'truncations' are set before the last step; an"
            " episode must end at its last step (split the episode when recording)"
        )
    return Episode(
        frames=np.ascontiguousarray(frames),
        actions=actions,
        task_reward=rewards.astype(np.float32),
        terminated=bool(term[-1]),
        truncated=bool(trunc[-1]),
    )


def _jpeg_frames(dataset: Any, space: Any) -> bool:
    """Whether Minari JPEG-encoded the frames (its default for uint8 images of 32x32 and up)."""
    try:
        from minari.dataset.minari_storage import is_image_space
    except ImportError:  # a Minari without JPEG support
        return False
    return bool(getattr(dataset.storage, "jpeg_encoding", False)) and is_image_space(space)


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a folder; choose another --out")
    if not out.is_dir() or not any(out.iterdir()):
        return
    if not (out / MANIFEST_NAME).is_file():
        raise FileExistsError(
            f"{out}: folder is not empty and holds no dataset ({MANIFEST_NAME}); refusing to"
            " replace it: choose another --out"
        )
    if not overwrite:
        raise FileExistsError(
            f"{out}: a dataset is already here; replace it with --overwrite, or choose another --out"
        )


def import_minari(
    source: str | Path,
    out: str | Path,
    *,
    overwrite: bool = False,
    progress: bool = True,
    action_names: Sequence[str] | None = None,
    image_key: str | None = None,
) -> list[EpisodeEntry]:
    """Convert a local Minari dataset (image observations, discrete actions) into a demo dataset.

    Args:
        source: a Minari dataset id found in the local Minari root (``$MINARI_DATASETS_PATH``),
            or the path of a dataset folder (the one holding ``data/``). Never downloaded.
        out: dataset folder to write. An existing dataset there is replaced only with
            ``overwrite``; a failed import leaves it untouched.
        action_names: names of the n actions; default: those stored by :func:`export_minari`,
            else ``a0`` .. ``a{n-1}`` (the raw action values).
        image_key: which key of a Dict observation space holds the frames; default: the only
            (H, W, 3) uint8 field, or the first of :data:`IMAGE_KEYS` present.

    Every episode is read and checked before anything is written (spaces, shapes, lengths,
    action range, episode ends), then the dataset is built in a temporary folder that replaces
    ``out`` when complete. Episode rewards become ``task_reward``; Minari's recorded reset seed
    becomes ``world_seed``.
    """
    out = Path(out)
    _check_out(out, overwrite)
    dataset, dataset_id, data = _open_source(source)
    key = _image_key(dataset.observation_space, dataset_id, image_key)
    space = dataset.observation_space.spaces[key] if key is not None else dataset.observation_space
    shape = tuple(int(s) for s in space.shape)
    n, start = _action_count(dataset.action_space, dataset_id)
    exported = _exported_fields(dataset.storage.metadata, dataset_id)
    if action_names is not None:
        names = _check_action_names(action_names, n, f"Minari dataset {dataset_id!r}")
    elif exported is not None:
        names = _check_action_names(
            exported["action_names"], n, f"Minari dataset {dataset_id!r}: metadata.{METADATA_KEY}"
        )
    else:
        names = tuple(f"a{start + i}" for i in range(n))
    kind: Literal["task", "diverse"] = "task"
    if exported is not None:
        env_id, kind = exported["env_id"], exported["kind"]
        env_config = {**exported["env_config"], "minari_dataset": dataset_id}
    elif dataset.env_spec is not None:
        env_id = str(dataset.env_spec.id)
        kwargs = json.loads(json.dumps(dict(dataset.env_spec.kwargs or {}), default=str))
        env_config = {**kwargs, "minari_dataset": dataset_id}
    else:
        env_id, env_config = f"minari:{dataset_id}", {"minari_dataset": dataset_id}
    if _jpeg_frames(dataset, space):
        log.warning(
            "Minari dataset %r stores its frames JPEG-encoded (lossy): the imported frames are"
            " the decoded JPEGs, not the env's exact images",
            dataset_id,
        )
    total = len(dataset)
    if total == 0:
        raise DatasetError(f"Minari dataset {dataset_id!r}: holds no episodes to import")
    with _minari_errors():
        with _unreadable(dataset_id, data):
            seeds = [
                m.get("seed") for m in dataset.storage.get_episode_metadata(dataset.episode_indices)
            ]
        with tqdm(total=total, desc="check", unit="ep", disable=not progress) as bar:
            for ep in _episodes(dataset, dataset_id, data):
                _convert(ep, dataset_id, key, n, start, shape)
                bar.update()
        out.parent.mkdir(parents=True, exist_ok=True)
        with replacing_folder(out) as tmp:
            writer = DemoWriter(
                tmp,
                kind=kind,
                env_id=env_id,
                env_config=env_config,
                obs_shape=(shape[0], shape[1], shape[2]),
                action_names=names,
            )
            with tqdm(total=total, desc="write", unit="ep", disable=not progress) as bar:
                for ep, seed in zip(_episodes(dataset, dataset_id, data), seeds, strict=True):
                    writer.append(
                        _convert(ep, dataset_id, key, n, start, shape),
                        source=IMPORT_SOURCE,
                        world_seed=None if seed is None else int(seed),
                        source_file=dataset_id,
                    )
                    bar.update()
            entries = list(writer.manifest.episodes)
    return entries


# --------------------------------------------------------------------------------------- export
