"""Shipped shape models: safetensors weights + a JSON sidecar that alone rebuilds the network.

The JSON carries the network kind and its config, so loading never guesses; it is checked against the tensors
(names and shapes) before anything is copied, and a mismatch fails with `ModelFileError` naming what differs.
Weights are stored as float16 to keep files a few MB; they are loaded as float32. `torch.load` is never used.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
VOXEL_SIZE = 0.01  # metres per voxel of every training set here


class ModelFileError(ValueError):
    """A weights file and its JSON do not describe the same network (or one of them is missing or unreadable)."""


@dataclass
class ShapeModel:
    """A frozen network plus what the engine needs to use it: config, held-out metrics, projection settings."""

    name: str  # 'aab', 'mug', 'aab_vae_gan', 'tiny'
    network: str  # 'pssnet' | 'vae_gan'
    net: nn.Module  # the PSSNet (for vae_gan: its generator), eval mode, requires_grad False
    config: object  # the net's config dataclass (.resolution, .latent_size)
    metrics: dict = field(default_factory=dict)
    projection: dict = field(default_factory=dict)
    voxel_size: float = VOXEL_SIZE
    meta: dict = field(default_factory=dict)  # everything else from the JSON (dataset, seed, commit, steps, ...)

    @property
    def resolution(self) -> int:
        return self.config.resolution

    @property
    def latent_size(self) -> int:
        return self.config.latent_size

    @property
    def device(self) -> torch.device:
        return next(self.net.parameters()).device

    def encode(self, known_occupied: Tensor, known_free: Tensor) -> tuple[Tensor, Tensor]:
        """(B, R, R, R) bool/float each -> mean, logvar (B, L) of the visual prior."""
        x = torch.stack([known_occupied, known_free], 1).to(self.device, torch.float32)
        return self.net.encode(x)

    def decode(self, z: Tensor, box_grad_tau: float = 0.0) -> Tensor:
        """(B, L) -> occupancy logits (B, R, R, R); differentiable in z (projection descends through it, with the
        box render's surrogate gradient `box_grad_tau`, `server.nets.pssnet.box_step`)."""
        return self.net.decode(z, box_grad_tau)

    def parameters_count(self) -> int:
        return sum(p.numel() for p in self.net.parameters())

    def summary(self) -> dict:
        """The `{name, network, resolution, latent_size, parameters, voxel_size, metrics}` row of `clasp models
        --json`."""
        return {
            "name": self.name,
            "network": self.network,
            "resolution": self.resolution,
            "latent_size": self.latent_size,
            "parameters": self.parameters_count(),
            "voxel_size": self.voxel_size,
            "metrics": self.metrics,
        }


def build_net(network: str, config: dict | str) -> tuple[nn.Module, object]:
    """A freshly initialised network and its config, from a config name or a config dict."""
    if network == "pssnet":
        from server.nets.pssnet import PSSNet, PSSNetConfig, get_config

        cfg = get_config(config) if isinstance(config, str) else PSSNetConfig.from_dict(config)
        return PSSNet(cfg), cfg
    if network == "vae_gan":
        from server.nets.pssnet import PSSNetConfig
        from server.nets.vae_gan import GAN_CONFIGS, VAE_GAN, get_config

        cfg = get_config(config) if isinstance(config, str) else PSSNetConfig.from_dict(config)
        return VAE_GAN(cfg, GAN_CONFIGS.get(config) if isinstance(config, str) else None), cfg
    raise ValueError(f"unknown network {network!r}; known: pssnet, vae_gan")


def inference_net(network: str, net: nn.Module) -> nn.Module:
    """The part of a trained network the engine uses: PSSNet itself, or VAE_GAN's generator (no critic)."""
    return net.vae if network == "vae_gan" else net


def _freeze(model: ShapeModel) -> ShapeModel:
    model.net.eval()
    for p in model.net.parameters():
        p.requires_grad_(False)
    return model


def resolve_device(device: str | torch.device) -> torch.device:
    """'auto' -> cuda when a GPU is visible, else cpu; any other name as torch spells it ('cpu', 'cuda', 'cuda:1').

    Resolved once where a device is chosen (settings, bench options), so everything after holds a real device.
    A named cuda device without a GPU fails here, with torch's message, rather than at the first decode.
    """
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except RuntimeError as exc:  # torch's message lists every device type it knows
        raise ValueError(f"device {str(device)!r}: {str(exc).splitlines()[0]}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {str(dev)!r} was asked for, but torch sees no CUDA GPU (use 'auto' or 'cpu')")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ValueError(f"device {str(dev)!r}: torch sees {torch.cuda.device_count()} CUDA GPU(s)")
    return dev


def build_untrained(
    network: str = "pssnet", config: str = "tiny", seed: int = 0, resolution: int | None = None, device: str = "cpu"
) -> ShapeModel:
    """A randomly initialised, frozen model: for tests and benches that need the interface, not the accuracy.

    `resolution` overrides the named config's grid side (e.g. a 32³ build of the 64³ CPU config for scaling).
    """
    torch.manual_seed(seed)
    cfg: str | dict = config
    if resolution is not None:
        net, _ = build_net(network, config)
        cfg = {**net.config.to_dict(), "resolution": int(resolution)}
    net, _ = build_net(network, cfg)
    net.to(device)
    gen = inference_net(network, net)
    name = config if network == "pssnet" else f"{config}_{network}"
    return _freeze(ShapeModel(name=name, network=network, net=gen, config=gen.config, meta={"config_name": config}))


def save_model(
    directory: Path, name: str, network: str, net: nn.Module, config: object, meta: dict, dtype=torch.float16
) -> tuple[Path, Path]:
    """Write <directory>/<name>.safetensors (inference weights only) and <name>.json; returns both paths."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    gen = inference_net(network, net)
    tensors = {k: v.detach().to("cpu", dtype).contiguous() for k, v in gen.state_dict().items()}
    weights, sidecar = directory / f"{name}.safetensors", directory / f"{name}.json"
    tmp = weights.with_suffix(".tmp")
    save_file(tensors, str(tmp), metadata={"name": name, "network": network})
    readable_as_umask_allows(tmp)
    tmp.replace(weights)
    doc = {
        "name": name,
        "network": network,
        "config": gen.config.to_dict(),
        "voxel_size": meta.pop("voxel_size", VOXEL_SIZE),
        "dtype": str(dtype).removeprefix("torch."),
        "metrics": meta.pop("metrics", {}),
        "projection": meta.pop("projection", {}),
        **meta,
    }
    write_json(sidecar, doc)
    return weights, sidecar


def readable_as_umask_allows(path: Path) -> None:
    """safetensors writes its files 0600 whatever the umask; a model is for other users to serve too (the
    container's server runs as its own user), as every other file written here is."""
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, 0o666 & ~mask)


def write_json(path: Path, doc: dict) -> None:
    """Replace `path` with `doc` in one step: a kill mid-write leaves the old file, never a half-written one."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(path)


def shipped_models(weights_dir: Path | None = None) -> list[str]:
    """Names of the models whose weights and JSON are both in `weights_dir` (default: the shipped ones).

    A training run's folder (`runs/NAME/`) holds `checkpoint.safetensors` + `.json` too, and may be the `--output`;
    a checkpoint's JSON names no network, so it is not listed as a model."""
    d = Path(weights_dir) if weights_dir is not None else WEIGHTS_DIR
    return sorted(p.stem for p in d.glob("*.safetensors") if _names_a_network(p.with_suffix(".json")))


def _names_a_network(sidecar: Path) -> bool:
    try:
        doc = json.loads(sidecar.read_text())
    except (OSError, json.JSONDecodeError):
        return sidecar.exists()  # listed, so that loading it gives the clear error for an unreadable JSON
    return not isinstance(doc, dict) or "network" in doc


def _check_tensors(name: str, expected: dict[str, Tensor], found: dict[str, Tensor]) -> None:
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    shapes = [
        f"{k}: file {tuple(found[k].shape)} vs config {tuple(v.shape)}"
        for k, v in expected.items()
        if k in found and tuple(found[k].shape) != tuple(v.shape)
    ]
    if missing or unexpected or shapes:
        parts = []
        if shapes:
            parts.append("shape mismatch " + "; ".join(shapes[:4]) + (" ..." if len(shapes) > 4 else ""))
        if missing:
            parts.append(f"missing tensors {missing[:4]}{' ...' if len(missing) > 4 else ''}")
        if unexpected:
            parts.append(f"unexpected tensors {unexpected[:4]}{' ...' if len(unexpected) > 4 else ''}")
        raise ModelFileError(f"model {name!r}: the weights do not match the config in its JSON: " + ", ".join(parts))


def load_model(name: str, weights_dir: Path | None = None, device: str = "cpu") -> ShapeModel:
    """Load <weights_dir>/<name>.safetensors + .json into a frozen ShapeModel on `device`."""
    d = Path(weights_dir) if weights_dir is not None else WEIGHTS_DIR
    weights, sidecar = d / f"{name}.safetensors", d / f"{name}.json"
    if not weights.exists() or not sidecar.exists():
        known = shipped_models(d)
        raise ModelFileError(f"no model {name!r} in {d} (need {name}.safetensors and {name}.json); found {known}")
    try:
        doc = json.loads(sidecar.read_text())
        network, config = doc["network"], doc["config"]
    except (json.JSONDecodeError, KeyError) as e:
        raise ModelFileError(f"model {name!r}: unreadable JSON {sidecar}: {e}") from e
    try:
        if network == "vae_gan":
            from server.nets.pssnet import PSSNet, PSSNetConfig

            cfg = PSSNetConfig.from_dict(config)
            net = PSSNet(cfg)
        else:
            net, cfg = build_net(network, config)
    except (TypeError, ValueError) as e:
        raise ModelFileError(f"model {name!r}: invalid config in {sidecar}: {e}") from e
    try:
        tensors = load_file(str(weights))
    except Exception as e:  # safetensors raises its own error types for truncated or foreign files
        raise ModelFileError(f"model {name!r}: unreadable weights {weights}: {e}") from e
    _check_tensors(name, net.state_dict(), tensors)
    net.load_state_dict({k: v.float() for k, v in tensors.items()})
    net.to(device)
    meta = {k: v for k, v in doc.items() if k not in ("name", "network", "config", "metrics", "projection")}
    model = ShapeModel(
        name=name,
        network=network,
        net=net,
        config=cfg,
        metrics=doc.get("metrics", {}),
        projection=doc.get("projection", {}),
        voxel_size=float(doc.get("voxel_size", VOXEL_SIZE)),
        meta=meta,
    )
    return _freeze(model)
