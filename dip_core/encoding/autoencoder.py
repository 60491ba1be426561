"""The frame autoencoder, trained once and frozen as the frame encoder.

Two architectures (``AEConfig.arch``):

- ``patch`` (default): every non-overlapping ``patch_size`` square of the frame is encoded on its
  own (a conv with kernel = stride = patch size, then a 1x1 conv to ``patch_latent`` codes, tanh)
  and decoded by the mirror image; the embedding is all patch codes side by side (9 x 9 patches x
  8 codes = 648 values at 64 px with 7-px patches, Crafter's tile size). A tree tile gets codes
  of its own instead of competing with the whole frame for one bottleneck.
- ``conv``: SAC-AE's encoder (Yarats et al.): ``num_layers`` conv layers x ``num_filters`` (3x3,
  the first ``downsample_layers`` with stride 2), FC -> LayerNorm -> tanh, ``latent_dim`` values;
  the decoder mirrors it.

Regularisation as in SAC-AE: L2 on the latent and weight decay on the decoder. The loss weights
each pixel by the rarity of its colour in the batch (``loss_weighting="rarity"``): colours are
quantised to 3 bits per channel, counted over the batch, and a pixel gets weight
``frequency ** -rarity_power`` (normalised to mean 1, clipped at ``max_weight``); ``"deviation"``
weights by the distance from the batch's per-position median frame, ``"mse"`` is plain.

Measured on TreeChop frames (``dip-rl pretrain-ae``; 25 demos and 40 diverse episodes, each in
its own training world; 15% of the episodes held out, plus frames of 12 held-out evaluation
worlds; 2,000 steps of batch 32, 1 thread, seed 0). The probe is a class-balanced logistic
regression on the embeddings predicting "a tree is on a tile next to the player":

| architecture                          | train s | tree-pixel MSE | probe, held-out episodes | probe, held-out worlds |
|---------------------------------------|---------|----------------|--------------------------|------------------------|
| conv, 32 f, 2 stride-2, 50-d (before) | ~120    | 0.016          | 0.75-0.86                | -                      |
| patch 7 px, 4 codes (324-d)           | 17.9    | 0.0003         | 0.954                    | -                      |
| patch 7 px, 8 codes (648-d, default)  | 17.5    | 0.0000         | 0.992                    | 0.984                  |
| patch 7 px, 16 codes (1296-d)         | 19.7    | 0.0001         | 0.995                    | -                      |

With the conv bottleneck trees came out as dark smudges; the patch model's reconstructions show
every tree texture (``reconstructions.png`` of the encoder folder).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path
from typing import Literal

import numpy as np
import pydantic
import torch
from PIL import Image
from torch import nn
from tqdm.auto import tqdm

from dip_core.data.demos import write_atomic
from dip_core.versioned import read_versioned, validate

logger = logging.getLogger(__name__)
ENCODER_FILE, DECODER_FILE, CONFIG_FILE = "encoder.pt", "decoder.pt", "config.json"
AE_SCHEMA_VERSION = 3
ARCH_FIELDS = (
    "arch",
    "image_size",
    "num_filters",
    "num_layers",
    "downsample_layers",
    "latent_dim",
    "patch_size",
    "patch_latent",
)
"""Config fields that fix the shapes of the weights."""


class AEConfig(pydantic.BaseModel):
    """Autoencoder architecture and training settings."""

    model_config = pydantic.ConfigDict(frozen=True, extra="forbid")

    arch: Literal["patch", "conv"] = "patch"
    """``patch``: each non-overlapping ``patch_size`` square of the frame is encoded on its own
    (a ViT-style patch embedding and its mirror), the embedding is every patch's code side by
    side; ``conv``: SAC-AE's conv stack and one FC bottleneck of ``latent_dim``."""
    image_size: Literal[64, 128] = 64
    """Frame height = width in pixels (RGB uint8 input)."""
    patch_size: int = pydantic.Field(7, ge=2)
    """``patch``: side of a patch in px. 7 at 64 px matches Crafter's tile grid (64 // 9)."""
    patch_latent: int = pydantic.Field(8, ge=1)
    """``patch``: code size per patch (embedding size = patches x this)."""
    num_filters: int = pydantic.Field(32, ge=1)
    """Filters of every conv layer (SAC-AE: 32)."""
    num_layers: int = pydantic.Field(4, ge=2)
    """Conv layers of the encoder (SAC-AE: 4)."""
    downsample_layers: int = pydantic.Field(2, ge=1)
    """Leading conv layers with stride 2; the rest have stride 1 (SAC-AE: 1; 2 is ~3x cheaper)."""
    latent_dim: int = pydantic.Field(50, ge=1)
    """Embedding size (SAC-AE: 50)."""
    lr: float = pydantic.Field(1e-3, gt=0)
    """Adam learning rate (SAC-AE)."""
    latent_l2: float = pydantic.Field(1e-6, ge=0)
    """L2 penalty on the latent (SAC-AE)."""
    decoder_weight_decay: float = pydantic.Field(1e-7, ge=0)
    """Weight decay of the decoder (SAC-AE)."""
    batch_size: int = pydantic.Field(32, ge=1)
    """Frames per step (SAC-AE trains on RL batches of 128; 32 fits a CPU budget)."""
    steps: int = pydantic.Field(2_000, ge=1)
    """Gradient steps (~2 min on one CPU thread with the default architecture)."""
    task_fraction: float = pydantic.Field(0.1, ge=0, le=1)
    """Share of each batch drawn from task frames; the rest from diverse frames (the paper)."""
    loss_weighting: Literal["rarity", "deviation", "mse"] = "rarity"
    """Per-pixel weighting of the reconstruction loss (see the module docstring)."""
    rarity_power: float = pydantic.Field(0.5, ge=0)
    """Exponent of the colour-rarity weight ``frequency ** -power``."""
    max_weight: float = pydantic.Field(20.0, ge=1)
    """Upper bound of a pixel weight (after normalising to mean 1)."""
    holdout_fraction: float = pydantic.Field(0.05, ge=0, lt=1)
    """Share of task and of diverse frames held out for the reported reconstruction error."""
    encode_batch: int = pydantic.Field(256, ge=1)
    """Frames per forward pass in ``FrozenEncoder.encode``."""

    @pydantic.model_validator(mode="after")
    def _check_layers(self) -> AEConfig:
        if self.downsample_layers > self.num_layers:
            raise ValueError(
                f"downsample_layers={self.downsample_layers} exceeds num_layers={self.num_layers}"
            )
        if self.conv_sizes[-1] < 1:
            raise ValueError(f"the conv stack shrinks {self.image_size}-px frames to nothing")
        if self.arch == "patch" and self.patch_size > self.image_size:
            raise ValueError(f"patch_size={self.patch_size} exceeds image_size={self.image_size}")
        return self

    @property
    def patches(self) -> int:
        """``patch``: patches per side (a remainder strip at the right and bottom is dropped)."""
        return self.image_size // self.patch_size

    @property
    def embedding_dim(self) -> int:
        """Size of an embedding: ``latent_dim`` (conv) or patches x ``patch_latent`` (patch)."""
        if self.arch == "patch":
            return self.patches**2 * self.patch_latent
        return self.latent_dim

    @property
    def strides(self) -> tuple[int, ...]:
        """Stride of each encoder conv layer."""
        return (2,) * self.downsample_layers + (1,) * (self.num_layers - self.downsample_layers)

    @property
    def conv_sizes(self) -> tuple[int, ...]:
        """Spatial size of the input and after each conv layer (3x3 kernels, no padding)."""
        sizes = [self.image_size]
        for stride in self.strides:
            sizes.append((sizes[-1] - 3) // stride + 1)
        return tuple(sizes)

    @property
    def conv_out(self) -> int:
        """Spatial size after the conv stack."""
        return self.conv_sizes[-1]


def _to_input(frames: torch.Tensor) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> float (B, 3, H, W) in [-0.5, 0.5]."""
    return frames.permute(0, 3, 1, 2).float() / 255.0 - 0.5


class ConvEncoder(nn.Module):
    """Frames (B, H, W, 3) uint8 -> embeddings (B, latent_dim) in (-1, 1)."""

    def __init__(self, cfg: AEConfig):
        super().__init__()
        f, ins = cfg.num_filters, [3] + [cfg.num_filters] * (cfg.num_layers - 1)
        convs = [nn.Conv2d(c, f, 3, stride=s) for c, s in zip(ins, cfg.strides, strict=True)]
        self.convs = nn.ModuleList(convs)
        self.fc = nn.Linear(f * cfg.conv_out**2, cfg.latent_dim)
        self.ln = nn.LayerNorm(cfg.latent_dim)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = _to_input(frames)
        for conv in self.convs:
            x = torch.relu(conv(x))
        return torch.tanh(self.ln(self.fc(x.flatten(1))))


class ConvDecoder(nn.Module):
    """Embeddings (B, latent_dim) -> reconstructions (B, 3, H, W) in input space ([-0.5, 0.5])."""

    def __init__(self, cfg: AEConfig):
        super().__init__()
        f, self.side, self.f = cfg.num_filters, cfg.conv_out, cfg.num_filters
        self.fc = nn.Linear(cfg.latent_dim, f * cfg.conv_out**2)
        sizes, strides = cfg.conv_sizes[::-1], cfg.strides[::-1]
        outs = [f] * (cfg.num_layers - 1) + [3]
        deconvs = []
        for i, (stride, out) in enumerate(zip(strides, outs, strict=True)):
            pad = sizes[i + 1] - ((sizes[i] - 1) * stride + 3)  # mirror the encoder's sizes
            deconvs.append(nn.ConvTranspose2d(f, out, 3, stride=stride, output_padding=pad))
        self.deconvs = nn.ModuleList(deconvs)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = torch.relu(self.fc(z)).view(-1, self.f, self.side, self.side)
        for deconv in self.deconvs[:-1]:
            x = torch.relu(deconv(x))
        return self.deconvs[-1](x)


class PatchEncoder(nn.Module):
    """Frames (B, H, W, 3) uint8 -> every patch's code, (B, patches**2 * patch_latent) in (-1, 1).

    A patch's code depends on that patch alone: a small object (a tree tile) gets codes of its
    own instead of competing with the whole frame for one bottleneck.
    """

    def __init__(self, cfg: AEConfig):
        super().__init__()
        self.crop = cfg.patches * cfg.patch_size
        self.embed = nn.Conv2d(3, cfg.num_filters, cfg.patch_size, stride=cfg.patch_size)
        self.code = nn.Conv2d(cfg.num_filters, cfg.patch_latent, 1)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = _to_input(frames)[:, :, : self.crop, : self.crop]
        return torch.tanh(self.code(torch.relu(self.embed(x)))).flatten(1)


class PatchDecoder(nn.Module):
    """Patch codes -> reconstructions (B, 3, H, W); the uncovered strip is predicted as 0."""

    def __init__(self, cfg: AEConfig):
        super().__init__()
        self.cfg = cfg
        self.hidden = nn.Conv2d(cfg.patch_latent, cfg.num_filters, 1)
        self.pixels = nn.ConvTranspose2d(cfg.num_filters, 3, cfg.patch_size, stride=cfg.patch_size)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        c = self.cfg
        x = z.view(-1, c.patch_latent, c.patches, c.patches)
        rec = self.pixels(torch.relu(self.hidden(x)))
        pad = c.image_size - rec.shape[-1]
        return nn.functional.pad(rec, (0, pad, 0, pad), value=-0.5)  # -0.5 is a black pixel


def make_encoder(cfg: AEConfig) -> nn.Module:
    """The encoder of ``cfg.arch``."""
    return PatchEncoder(cfg) if cfg.arch == "patch" else ConvEncoder(cfg)


def make_decoder(cfg: AEConfig) -> nn.Module:
    """The decoder of ``cfg.arch``."""
    return PatchDecoder(cfg) if cfg.arch == "patch" else ConvDecoder(cfg)


class Autoencoder(nn.Module):
    def __init__(self, cfg: AEConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = make_encoder(cfg)
        self.decoder = make_decoder(cfg)

    def forward(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(latent (B, latent_dim), reconstruction (B, 3, H, W) in [-0.5, 0.5])."""
        z = self.encoder(frames)
        return z, self.decoder(z)

    @torch.inference_mode()
    def reconstruct(self, frames: np.ndarray) -> np.ndarray:
        """uint8 (B, H, W, 3) -> reconstructed uint8 (B, H, W, 3)."""
        self.eval()
        device = next(self.parameters()).device
        _, rec = self(torch.from_numpy(np.ascontiguousarray(frames)).to(device))
        rec = ((rec + 0.5).clamp(0, 1) * 255).round().byte()
        return rec.permute(0, 2, 3, 1).cpu().numpy()


def pixel_weights(frames: torch.Tensor, cfg: AEConfig) -> torch.Tensor:
    """Per-pixel loss weights (B, 1, H, W) for uint8 frames (B, H, W, 3), mean 1."""
    b, h, w, _ = frames.shape
    if cfg.loss_weighting == "mse":
        return torch.ones(b, 1, h, w, device=frames.device)
    if cfg.loss_weighting == "rarity":
        q = (frames >> 5).long()  # 3 bits per channel -> 512 colour bins
        codes = (q[..., 0] * 64 + q[..., 1] * 8 + q[..., 2]).reshape(-1)
        freq = torch.bincount(codes, minlength=512).float() / codes.numel()
        raw = freq[codes].reshape(b, 1, h, w) ** -cfg.rarity_power
    else:  # deviation from the batch's per-position median frame
        x = frames.float() / 255.0
        dev = (x - x.median(dim=0, keepdim=True).values).abs().sum(-1)
        raw = (1.0 + 10.0 * dev).reshape(b, 1, h, w)
    return (raw / raw.mean()).clamp(max=cfg.max_weight)


@dataclasses.dataclass(frozen=True)
class AEReport:
    """Outcome of ``train_autoencoder``."""

    steps: int
    """Gradient steps taken."""
    final_loss: float
    """Weighted training loss, mean over the last 100 steps."""
    holdout_mse_task: float | None
    """Plain MSE (pixels in [0, 1]) on held-out task frames (None without a holdout)."""
    holdout_mse_diverse: float | None
    """Plain MSE on held-out diverse frames (None without diverse frames or holdout)."""
    holdout_rare_mse_task: float | None
    """MSE on the rarest ~5% pixels (by colour) of the held-out task frames: the trees."""
    seconds: float
    """Wall-clock training time."""


def _split(frames: np.ndarray, frac: float, rng: np.random.Generator):
    perm = rng.permutation(len(frames))
    n_hold = int(round(len(frames) * frac)) if len(frames) >= 20 else 0
    return frames[perm[n_hold:]], frames[perm[:n_hold]]


def _check_frames(frames: np.ndarray, cfg: AEConfig, name: str) -> None:
    want = (cfg.image_size, cfg.image_size, 3)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[1:] != want:
        raise ValueError(
            f"{name}: expected uint8 frames (N, {want[0]}, {want[1]}, 3), "
            f"got {frames.dtype} {frames.shape}; set AEConfig.image_size or resize the frames"
        )


def _train_and_holdout(task_frames, diverse_frames, holdout, cfg: AEConfig, rng):
    """(task, task_hold, div, div_hold); ``div``/``div_hold`` are empty without diverse frames."""
    _check_frames(task_frames, cfg, "task_frames")
    if diverse_frames is None:
        diverse_frames = task_frames[:0]
    _check_frames(diverse_frames, cfg, "diverse_frames")
    if holdout is None:
        task, task_hold = _split(task_frames, cfg.holdout_fraction, rng)
        div, div_hold = _split(diverse_frames, cfg.holdout_fraction, rng)
        return task, task_hold, div, div_hold
    task_hold, div_hold = holdout[0], holdout[1] if holdout[1] is not None else task_frames[:0]
    _check_frames(task_hold, cfg, "holdout task frames")
    _check_frames(div_hold, cfg, "holdout diverse frames")
    return task_frames, task_hold, diverse_frames, div_hold


def _optimizer(model: Autoencoder, cfg: AEConfig) -> torch.optim.Optimizer:
    groups = [
        {"params": model.encoder.parameters()},
        {"params": model.decoder.parameters(), "weight_decay": cfg.decoder_weight_decay},
    ]
    return torch.optim.Adam(groups, lr=cfg.lr)


def train_autoencoder(
    task_frames: np.ndarray,
    diverse_frames: np.ndarray | None,
    cfg: AEConfig | None = None,
    *,
    seed: int,
    holdout: tuple[np.ndarray, np.ndarray | None] | None = None,
    progress: bool = True,
    device: str | torch.device = "cpu",
) -> tuple[Autoencoder, AEReport]:
    """Train an autoencoder on batches mixing task frames (``cfg.task_fraction``) and diverse frames.

    Both frame sets are uint8 (N, H, W, 3). Without diverse frames every row is a task frame.
    ``holdout`` = (task, diverse) frames the caller kept out (e.g. whole episodes) for the report;
    without it, ``cfg.holdout_fraction`` of each set is split off at random. The model trains
    on ``device`` and is returned on the CPU (where it is saved and probed).
    """
    cfg = cfg or AEConfig()
    rng = np.random.default_rng(seed)
    task, task_hold, div, div_hold = _train_and_holdout(
        task_frames, diverse_frames, holdout, cfg, rng
    )
    n_task = cfg.batch_size if not len(div) else int(round(cfg.batch_size * cfg.task_fraction))
    with torch.random.fork_rng(devices=[]):  # torch's initialisers use the global generator
        torch.manual_seed(seed)
        model = Autoencoder(cfg).to(device)
    opt = _optimizer(model, cfg)
    t0, losses = time.perf_counter(), []
    model.train()
    for _ in tqdm(range(cfg.steps), desc="autoencoder", disable=not progress):
        rows = [task[rng.integers(0, len(task), n_task)]]
        if len(div):
            rows.append(div[rng.integers(0, len(div), cfg.batch_size - n_task)])
        batch = torch.from_numpy(np.concatenate(rows)).to(device)
        losses.append(_train_step(model, opt, batch, cfg))
    seconds = time.perf_counter() - t0
    model = model.cpu()
    report = AEReport(
        steps=cfg.steps,
        final_loss=float(np.mean(losses[-100:])),
        holdout_mse_task=reconstruction_error(model, task_hold) if len(task_hold) else None,
        holdout_mse_diverse=reconstruction_error(model, div_hold) if len(div_hold) else None,
        holdout_rare_mse_task=rare_pixel_error(model, task_hold) if len(task_hold) else None,
        seconds=seconds,
    )
    logger.info("autoencoder: %s", report)
    return model, report


def _train_step(model: Autoencoder, opt: torch.optim.Optimizer, frames, cfg: AEConfig) -> float:
    z, rec = model(frames)
    target = _to_input(frames)
    weights = pixel_weights(frames, cfg)
    rec_loss = (weights * (rec - target) ** 2).mean()
    loss = rec_loss + cfg.latent_l2 * (0.5 * z.pow(2).sum(1)).mean()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return rec_loss.item()


def _errors(model: Autoencoder, frames: np.ndarray) -> np.ndarray:
    """Squared error per pixel (N, H, W), pixels in [0, 1], averaged over channels."""
    out = []
    for i in range(0, len(frames), 256):
        chunk = frames[i : i + 256]
        rec = model.reconstruct(chunk).astype(np.float32) / 255.0
        out.append(((rec - chunk.astype(np.float32) / 255.0) ** 2).mean(-1))
    return np.concatenate(out)


def reconstruction_error(model: Autoencoder, frames: np.ndarray, mask=None) -> float:
    """MSE of reconstructions (pixels in [0, 1]); only where ``mask`` (N, H, W) if given."""
    err = _errors(model, frames)
    return float(err[mask].mean() if mask is not None else err.mean())


def rare_pixel_error(model: Autoencoder, frames: np.ndarray, share: float = 0.05) -> float:
    """MSE on the ``share`` of pixels whose colour is rarest in ``frames``."""
    w = pixel_weights(torch.from_numpy(frames), AEConfig(loss_weighting="rarity", max_weight=1e9))
    w = w[:, 0].numpy()
    return reconstruction_error(model, frames, w >= np.quantile(w, 1 - share))


def save_reconstructions(model: Autoencoder, frames: np.ndarray, path: str | Path) -> Path:
    """Write a PNG grid: originals on the top row, reconstructions below (up to 16 frames)."""
    frames = frames[:16]
    rec = model.reconstruct(frames)
    grid = np.concatenate([np.concatenate(list(frames), 1), np.concatenate(list(rec), 1)], 0)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(grid).save(path)
    return path


def save_autoencoder(model: Autoencoder, cfg: AEConfig, directory: str | Path) -> Path:
    """Write ``encoder.pt``, ``decoder.pt`` (state dicts) and ``config.json`` to ``directory``."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    torch.save(model.encoder.state_dict(), d / ENCODER_FILE)
    torch.save(model.decoder.state_dict(), d / DECODER_FILE)
    meta = {"schema_version": AE_SCHEMA_VERSION, "config": cfg.model_dump()}
    # Written last and atomically: a folder with a config.json holds a complete model.
    write_atomic(d / CONFIG_FILE, json.dumps(meta, indent=2))
    return d


def load_config(directory: str | Path) -> AEConfig:
    """Read and validate ``config.json`` of a saved autoencoder (schema 1 had one stride-2 layer,
    schemas 1-2 only the conv architecture)."""
    path = Path(directory) / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no trained autoencoder here (no config.json); pre-train one with "
            f"dip-rl pretrain-ae --out {Path(directory)}, or set the config's encoder to a "
            "folder that holds one (a relative path is read from the working directory)"
        )
    fix = "delete the folder and retrain (dip-rl pretrain-ae)"
    meta, version = read_versioned(path, (1, 2, AE_SCHEMA_VERSION), fix=fix)
    config = dict(meta.get("config", {}))
    if version == 1:  # written before ``downsample_layers`` existed: SAC-AE's single stride 2
        config.setdefault("downsample_layers", 1)
    if version in (1, 2):  # written before ``arch`` existed: the conv autoencoder
        config.setdefault("arch", "conv")
    return validate(AEConfig, config, path, where="config")


class FrozenEncoder:
    """A trained encoder in eval mode with frozen parameters: frames -> float32 embeddings."""

    def __init__(self, encoder: nn.Module, cfg: AEConfig, device: str | torch.device = "cpu"):
        self.cfg = cfg
        self.device = torch.device(device)
        self.net = encoder.eval().requires_grad_(False).to(self.device)

    @property
    def latent_dim(self) -> int:
        return self.cfg.embedding_dim

    @property
    def patch_grid(self) -> tuple[int, int] | None:
        """(patches per side, codes per patch) of a patch encoder; None for the conv one."""
        return (self.cfg.patches, self.cfg.patch_latent) if self.cfg.arch == "patch" else None

    def encode(self, frames: np.ndarray) -> np.ndarray:
        """uint8 (B, H, W, 3) -> float32 (B, latent_dim), in chunks of ``cfg.encode_batch``."""
        _check_frames(frames, self.cfg, "FrozenEncoder.encode frames")
        out = np.empty((len(frames), self.cfg.embedding_dim), dtype=np.float32)
        with torch.inference_mode():
            for i in range(0, len(frames), self.cfg.encode_batch):
                chunk = torch.from_numpy(
                    np.ascontiguousarray(frames[i : i + self.cfg.encode_batch])
                )
                out[i : i + len(chunk)] = self.net(chunk.to(self.device)).cpu().numpy()
        return out


def _load_state(path: Path, module: nn.Module, cfg: AEConfig) -> None:
    if not path.is_file():
        raise FileNotFoundError(f"autoencoder weights {path} not found")
    state = torch.load(path, map_location="cpu", weights_only=True)
    want = module.state_dict()
    for key, tensor in want.items():
        if key not in state or state[key].shape != tensor.shape:
            got = tuple(state[key].shape) if key in state else "missing"
            arch = ", ".join(f"{f}={getattr(cfg, f)}" for f in ARCH_FIELDS)
            raise ValueError(
                f"{path}: weight '{key}' has shape {got}, but config.json ({arch}) needs "
                f"{tuple(tensor.shape)}: the config does not match the weights"
            )
    module.load_state_dict(state)


def load_encoder(
    directory: str | Path, expected: AEConfig | None = None, device: str | torch.device = "cpu"
) -> FrozenEncoder:
    """Load ``encoder.pt`` + ``config.json`` from ``directory`` as a ``FrozenEncoder`` on
    ``device``.

    With ``expected``, architecture fields must match it (e.g. the run config's encoder).
    """
    d = Path(directory)
    cfg = load_config(d)
    if expected is not None:
        fields = ARCH_FIELDS
        diff = [f for f in fields if getattr(cfg, f) != getattr(expected, f)]
        if diff:
            detail = ", ".join(
                f"{f}={getattr(cfg, f)} (expected {getattr(expected, f)})" for f in diff
            )
            raise ValueError(f"{d / CONFIG_FILE}: encoder config mismatch: {detail}")
    encoder = make_encoder(cfg)
    _load_state(d / ENCODER_FILE, encoder, cfg)
    return FrozenEncoder(encoder, cfg, device)


def load_autoencoder(directory: str | Path) -> Autoencoder:
    """Load encoder and decoder (e.g. to look at reconstructions of a saved model)."""
    d = Path(directory)
    cfg = load_config(d)
    model = Autoencoder(cfg)
    _load_state(d / ENCODER_FILE, model.encoder, cfg)
    _load_state(d / DECODER_FILE, model.decoder, cfg)
    return model.eval()
