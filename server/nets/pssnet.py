"""PSSNet: the probabilistic shape-completion VAE whose latent CLASP projects (DESIGN.md §3, Saund & Berenson 2020).

Input: a 2-channel 64³ grid (known_occupied, known_free) from one view along +x. Output: 64³ occupancy logits.
The 200-d latent is split into 176 shape features and a 24-d box part (the 8 corners of the object's bounding box,
in grid coordinates scaled to [-1, 1]). Training follows the authors: the decoder sees the sampled features plus
the *true* box, and the box part is fitted by a Gaussian NLL, so its variance is calibrated; at inference the box
is sampled from the encoder's Gaussian. That variance is where the samples' diversity on occluded depth comes from:
single-view conditional VAEs learn to ignore feature noise, so "best of 10" would equal the mean without it.

Three additions, each switchable in the config, make the narrow network that trains on a 2-core CPU work:
- coordinate channels on the encoder input, so conv + ReLU + max-pool can read off extents directly
  (ReLU(coord + occupied·K − K) pooled with max is the occupied voxels' largest coordinate);
- a soft box rendered from the 24 box dims and fed to every decoder stage, so the decoder only learns the residual
  between the bounding box and the shape. It stays differentiable in the box corners, which is what projection
  needs: a contact behind the seen face can pull the back face out (from more than a few voxels away only with
  the surrogate gradient of `box_step`);
- the seen surface's moments (its voxel count, mean and spread of each coordinate) fed straight to the encoder
  head. Max-pooling reads extremes, and under the paper's depth noise the extreme depth of a flat face is 2-7
  voxels off, while the mean depth places it within half a voxel (std 0.45 on held-out boxes). The seen face's
  depth is the one certain thing in a view, and a box whose decoded face sits one voxel too deep misses it all.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass
class PSSNetConfig:
    resolution: int = 64  # grid side; must be 4·2^k so four pools reach 4³
    latent_size: int = 200  # authors' 200-d latent
    box_size: int = 24  # last dims of the latent: 8 corners × 3; 0 disables the box part (VAE_GAN)
    width: int = 8  # base channels: encoder width·(1,2,4,8), decoder the reverse; the authors used 64
    encoder_kernel: int = 3  # Conv3d kernel of each encoder block (authors: 2; odd keeps "same" padding symmetric)
    stem_stride: int = 1  # 2 replaces the first conv + pool by a 2×2×2 stride-2 conv: 8× less work at 64³ on CPU
    decoder_min_channels: int = 4  # floor on the decoder's channels so the 32³ stage keeps a few at tiny widths
    decoder_width: int = 0  # the decoder's width (channels 8w, 4w, 2w, w); 0 is the encoder's `width`
    overlap_levels: int = 0  # how many of the coarsest transposed convs take a 4³ kernel (stride 2, padding 1), so
    # neighbouring cells share children; 0 is the octree, where each voxel depends on its ancestors alone
    coord_channels: bool = True  # append x, y, z coordinates to the encoder input (see module docstring)
    surface_moments: bool = False  # give the encoder head the seen surface's voxel count and mean/std coordinates
    box_render: bool = True  # feed the rendered soft box to each decoder stage
    box_tau: float = 0.5  # render edge softness in voxels: sharp enough for 1-voxel IoU, soft enough for gradients
    box_bias: bool = True  # with box_render, also add the scaled soft box to the output logits (start as the box)
    pos_weight: float = 3.0  # BCE weight on occupied voxels: measured here to lift recall and IoU for thin boxes
    surface_weight: float = 1.0  # extra BCE weight on the truth's visible surface (first hits along +x): under 2-voxel
    # depth noise the seen face's x is uncertain, and losing it costs the belief its one certain evidence
    kl_weight: float = 1.0  # ELBO weight on the feature KL (reconstruction is a sum over voxels)
    free_bits: float = 0.0  # KL floor per feature dim (nats); 0 is the plain ELBO
    box_weight: float = 1.0  # weight of the Gaussian NLL of the true box
    box_teacher_noise: float = 0.5  # std (voxels) of noise on the true box given to the decoder in training,
    # so it tolerates the encoder's small box errors at inference
    logvar_min: float = -12.0  # clamp on predicted log-variances: keeps the NLL finite on exact visible edges
    logvar_max: float = 4.0
    extra: dict = field(default_factory=dict)  # free-form notes carried into checkpoints

    def __post_init__(self) -> None:
        # the box part is read as 8 corners × 3 (`box_extents`); any other size loads, then fails at the first decode
        if self.box_size not in (0, 24) or self.box_size >= self.latent_size:
            raise ValueError(f"box_size must be 0 or 24 and below latent_size {self.latent_size}, got {self.box_size}")

    @property
    def feature_size(self) -> int:
        return self.latent_size - self.box_size

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> PSSNetConfig:
        names = {f for f in cls.__dataclass_fields__}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown PSSNetConfig fields: {sorted(unknown)}")
        return cls(**d)


CONFIGS: dict[str, PSSNetConfig] = {
    # trains in seconds: for tests only
    "tiny": PSSNetConfig(width=2, encoder_kernel=2, stem_stride=2, decoder_min_channels=2),
    # the narrow CPU network: trains to useful accuracy in about an hour on one core (the previous shipped aab)
    "cpu": PSSNetConfig(width=8, stem_stride=2, box_weight=5.0),
    # the shipped mug: the cpu config with the seen surface weighted 4× (aab trained this way recalled more of the
    # seen face, 0.84 vs 0.78, but its latent projected far worse)
    "cpu_surface": PSSNetConfig(width=8, stem_stride=2, box_weight=5.0, surface_weight=4.0),
    # cpu_surface with twice the decoder's channels, and with lateral mixing in its three coarse levels: two ways
    # to give the decoder room for a mug's 2-voxel walls. On mug at 3.5k steps (docs/MODELS.md) they lift the mesh
    # mug's decoder ceiling 0.549 -> 0.606 and 0.625; overlap, trained to cpu_surface's 9308 steps, ships as
    # mug_overlap (0.680, against mug's 0.642)
    "cpu_surface_wide": PSSNetConfig(width=8, stem_stride=2, box_weight=5.0, surface_weight=4.0, decoder_width=16),
    "cpu_surface_overlap": PSSNetConfig(width=8, stem_stride=2, box_weight=5.0, surface_weight=4.0, overlap_levels=3),
    # cpu_surface without the box bias on the output logits (the stages still read the rendered box). Measured on mug
    # against cpu_surface at the same budget (docs/MODELS.md): shapes fuller, not emptier (1193 vs 1077 voxels for
    # the mesh mug's 544), best-of-10 IoU 0.413 vs 0.429; not shipped
    "cpu_surface_nobias": PSSNetConfig(width=8, stem_stride=2, box_weight=5.0, surface_weight=4.0, box_bias=False),
    # the cpu config with the decoder trained on a box as wrong as the encoder's (about ±1 voxel, measured on the
    # shipped aab, whose front face lands one voxel too deep on 22 % of held-out boxes and so misses the whole seen
    # face). Measured on aab (docs/MODELS.md): visible recall 0.78 -> 0.81 but best-of-10 IoU 0.82 -> 0.76; not shipped
    "cpu_box_noise": PSSNetConfig(width=8, stem_stride=2, box_weight=5.0, box_teacher_noise=1.0),
    # the shipped aab: the cpu config whose encoder head also reads the seen surface's moments (module docstring);
    # visible recall 0.78 -> 0.91 on aab
    "cpu_moments": PSSNetConfig(width=8, stem_stride=2, box_weight=5.0, surface_moments=True),
    # the authors' width (64-128-256-512 encoder, k=2): about 22.5M parameters, for GPUs
    "paper": PSSNetConfig(width=64, encoder_kernel=2, coord_channels=False, box_render=False, pos_weight=1.0),
}


def get_config(name: str) -> PSSNetConfig:
    if name not in CONFIGS:
        raise ValueError(f"unknown PSSNet config {name!r}; known: {sorted(CONFIGS)}")
    c = CONFIGS[name]
    return PSSNetConfig.from_dict({**c.to_dict(), "extra": dict(c.extra)})


# ---------------------------------------------------------------------------------------------------------------
# box helpers


def box_corners(lo: Tensor, hi: Tensor, resolution: int) -> Tensor:
    """(B, 3) voxel-index lower corners and exclusive upper corners -> (B, 24) box latent in [-1, 1].

    Corner c = 4·bx + 2·by + bz takes hi on the axes whose bit is set, so dim 3c + a is corner c's axis a.
    """
    lo_n = lo.float() / resolution * 2 - 1
    hi_n = hi.float() / resolution * 2 - 1
    bits = torch.tensor([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)], dtype=torch.bool, device=lo.device)
    corners = torch.where(bits[None], hi_n[:, None, :], lo_n[:, None, :])  # (B, 8, 3)
    return corners.reshape(-1, 24)


def box_extents(box: Tensor) -> tuple[Tensor, Tensor]:
    """(B, 24) box latent -> (lo, hi), each (B, 3) in [-1, 1] units: the mean of the four corners on each side.

    The mean (not min/max) spreads a constraint's gradient over all corners that describe a face.
    """
    corners = box.reshape(-1, 8, 3)
    bits = torch.tensor([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)], dtype=box.dtype, device=box.device)
    hi = (corners * bits).sum(1) / 4
    lo = (corners * (1 - bits)).sum(1) / 4
    return lo, hi


def box_step(d: Tensor, tau: float, grad_tau: float = 0.0) -> Tensor:
    """sigmoid(d / tau): the render's soft inside test of a signed distance d to a face (tau in d's units).

    With grad_tau > 0 the value is the same but the backward pass also carries the gradient of sigmoid(d / grad_tau).
    The sharp step's gradient vanishes a few voxels from a face (sigmoid'(-12) is 6e-6, 6 voxels out at tau 0.5),
    so a contact 6 voxels behind a particle's back face cannot pull the face out; the wide step reaches it.
    Training never differentiates the render in the box (the decoder is given the true box), so this is a
    projection setting (`ProjectionSettings.box_grad_tau`) and changes no decoded shape.
    """
    p = torch.sigmoid(d / tau)
    if grad_tau > 0:
        wide = torch.sigmoid(d / grad_tau)
        p = p + (wide - wide.detach())
    return p


def render_box(box: Tensor, resolution: int, tau_voxels: float, grad_tau_voxels: float = 0.0) -> Tensor:
    """(B, 24) box latent -> (B, 1, r, r, r) soft occupancy in [0, 1] at grid side `resolution`.

    sigmoid(d / tau) of the signed distance d to the nearest face (positive inside), so every voxel centre inside
    the box, corners included, is above 0.5 and every one outside below; the distance is the minimum of three
    per-axis profiles, which costs B·r³ comparisons and no more. `grad_tau_voxels`: see `box_step`.
    """
    lo, hi = box_extents(box)
    u = (torch.arange(resolution, device=box.device, dtype=box.dtype) + 0.5) / resolution * 2 - 1  # (r,)
    d = torch.minimum(u[None, None] - lo[..., None], hi[..., None] - u[None, None])  # (B, 3, r) inside > 0
    dx, dy, dz = d[:, 0, :, None, None], d[:, 1, None, :, None], d[:, 2, None, None, :]
    dist = torch.minimum(torch.minimum(dx, dy), dz)  # (B, r, r, r)
    unit = 2 / resolution  # one voxel in [-1, 1] units
    return box_step(dist, tau_voxels * unit, grad_tau_voxels * unit)[:, None]


def coordinate_grid(resolution: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    """(1, 3, r, r, r) voxel-centre coordinates in [-1, 1]."""
    u = (torch.arange(resolution, device=device, dtype=dtype) + 0.5) / resolution * 2 - 1
    return torch.stack(torch.meshgrid(u, u, u, indexing="ij"))[None]


SURFACE_MOMENTS = 7  # log-count, mean (x, y, z), std (x, y, z)


def surface_moments(known_occupied: Tensor) -> Tensor:
    """(B, R, R, R) seen-surface occupancy -> (B, 7) float32: log(1 + count) / log(R³), then the mean and the
    standard deviation of the voxel-centre coordinates in [-1, 1] (zeros for an empty view). Always float32: under
    bf16 autocast a sum over a thousand voxels would lose a tenth of a voxel, the precision this is for."""
    r = known_occupied.shape[-1]
    with torch.autocast(known_occupied.device.type, enabled=False):
        occ = known_occupied.float().flatten(1)  # (B, R³)
        n = occ.sum(1, keepdim=True)  # (B, 1)
        coords = coordinate_grid(r, occ.device, occ.dtype).flatten(2)[0]  # (3, R³)
        mean = occ @ coords.T / n.clamp(min=1)  # (B, 3)
        var = (occ @ coords.pow(2).T / n.clamp(min=1) - mean.pow(2)).clamp(min=0)
    return torch.cat([(1 + n).log() / math.log(r**3), mean, var.sqrt()], 1)


# ---------------------------------------------------------------------------------------------------------------
# modules


class EncoderBlock(nn.Module):
    """Conv3d "same" + ReLU + MaxPool(2): the authors' block; halves the side. With stride 2, a patchifying
    2×2×2 stride-2 conv + ReLU instead, which halves the side without ever holding full-resolution features."""

    def __init__(self, c_in: int, c_out: int, kernel: int, stride: int = 1) -> None:
        super().__init__()
        self.kernel, self.stride = kernel, stride
        self.conv = nn.Conv3d(c_in, c_out, 2, stride=2) if stride == 2 else nn.Conv3d(c_in, c_out, kernel)

    def forward(self, x: Tensor) -> Tensor:
        if self.stride == 2:
            return F.relu(self.conv(x))
        k = self.kernel - 1  # "same" padding, the extra voxel after (TF convention) for even kernels
        x = F.pad(x, (k // 2, k - k // 2) * 3)
        return F.max_pool3d(F.relu(self.conv(x)), 2)


class Encoder(nn.Module):
    """(B, 2, R, R, R) -> mean, logvar (B, L)."""

    def __init__(self, config: PSSNetConfig) -> None:
        super().__init__()
        self.config = config
        w = config.width
        chans = [2 + (3 if config.coord_channels else 0), w, 2 * w, 4 * w, 8 * w]
        strides = [config.stem_stride, 1, 1, 1]
        self.blocks = nn.ModuleList(
            EncoderBlock(a, b, config.encoder_kernel, s) for a, b, s in zip(chans, chans[1:], strides, strict=False)
        )
        self.side = config.resolution // 16
        moments = SURFACE_MOMENTS if config.surface_moments else 0
        self.head = nn.Linear(chans[-1] * self.side**3 + moments, 2 * config.latent_size)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        c = self.config
        extra = [surface_moments(x[:, 0])] if c.surface_moments else []
        if c.coord_channels:
            coords = coordinate_grid(c.resolution, x.device, x.dtype).expand(x.shape[0], -1, -1, -1, -1)
            x = torch.cat([x, coords], 1)  # (B, 5, R, R, R)
        for block in self.blocks:
            x = block(x)  # (B, C, R/2^i, ...)
        h = self.head(torch.cat([x.flatten(1).float(), *extra], 1))  # (B, 2L)
        mean, logvar = h.chunk(2, dim=1)
        return mean, logvar.clamp(c.logvar_min, c.logvar_max)


class OverlapUp(nn.ConvTranspose3d):
    """A 4³ stride-2 transposed conv (`overlap_levels`) fed channels-last: on CPU, oneDNN's kernel runs the three
    levels' forward and backward about 1.5x faster that way, with the same output. The weights are the library's."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__(c_in, c_out, 4, stride=2, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return super().forward(x.contiguous(memory_format=torch.channels_last_3d))


class Decoder(nn.Module):
    """(B, L) -> logits (B, R, R, R): Dense to 4³, then four 2×2×2 stride-2 transposed convs, the last one straight
    to 1-channel logits at 64³ (a full-resolution feature stage with a 3³ output conv cost 5× more on CPU). With
    `box_render`, the soft box is an extra input channel of each stage and (with `box_bias`), scaled, a bias on the
    output logits. `overlap_levels` gives the coarsest levels 4³ kernels instead: a 2×2×2 tree draws a thin wall
    from each cell's own features only, and whether that is what caps the mug's fit is what the option measures."""

    def __init__(self, config: PSSNetConfig) -> None:
        super().__init__()
        self.config = config
        w, m = config.decoder_width or config.width, config.decoder_min_channels
        self.chans = [8 * w, max(4 * w, m), max(2 * w, m), max(w, m), 1]
        self.side = config.resolution // 16
        self.extra = 1 if (config.box_render and config.box_size > 0) else 0
        self.fc = nn.Linear(config.latent_size, self.chans[0] * self.side**3)
        if not 0 <= config.overlap_levels <= len(self.chans) - 1:
            raise ValueError(f"overlap_levels must be 0…{len(self.chans) - 1}, got {config.overlap_levels}")
        self.ups = nn.ModuleList(
            OverlapUp(a + self.extra, b)
            if i < config.overlap_levels
            else nn.ConvTranspose3d(a + self.extra, b, 2, stride=2)
            for i, (a, b) in enumerate(itertools.pairwise(self.chans))
        )
        if self.extra and config.box_bias:
            # start as "the rendered box" (logit about ±4 next to the faces, saturating at ±8 away from them), so
            # training refines a box rather than noise, and the empty bulk of the grid costs almost no loss
            self.box_scale = nn.Parameter(torch.tensor(8.0))
        elif self.extra:  # no bias: a fixed 0, so every decode path (server.belief.decode, .sparse) stays one
            self.register_buffer("box_scale", torch.tensor(0.0))

    def forward(self, z: Tensor, box_grad_tau: float = 0.0) -> Tensor:
        """`box_grad_tau` (fine voxels): the render's surrogate gradient width, see `box_step`."""
        c = self.config
        b = z.shape[0]
        x = F.relu(self.fc(z)).view(b, self.chans[0], self.side, self.side, self.side)  # (B, 8w, 4, 4, 4)
        box = z[:, -c.box_size :].float() if self.extra else None
        for i, up in enumerate(self.ups):
            if box is not None:
                k = x.shape[-1] / c.resolution  # this stage's voxels per fine voxel
                x = torch.cat([x, render_box(box, x.shape[-1], c.box_tau * k, box_grad_tau * k).to(x.dtype)], 1)
            x = up(x)  # side doubles: (B, C_i, 2s, 2s, 2s)
            if i < len(self.ups) - 1:
                x = F.relu(x)
        logits = x[:, 0].float()  # (B, R, R, R)
        if box is not None:
            soft = render_box(box, c.resolution, c.box_tau, box_grad_tau)[:, 0]
            logits = logits + self.box_scale * (2 * soft - 1)
        return logits


class PSSNet(nn.Module):
    """The VAE. `forward(x, target)` returns (logits, losses) with losses None when no target is given."""

    def __init__(self, config: PSSNetConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = Encoder(config)
        self.decoder = Decoder(config)

    def encode(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(B, 2, R, R, R) float (known_occupied, known_free) -> mean, logvar (B, L)."""
        return self.encoder(x)

    def decode(self, z: Tensor, box_grad_tau: float = 0.0) -> Tensor:
        """(B, L) -> occupancy logits (B, R, R, R)."""
        return self.decoder(z, box_grad_tau)

    def forward(
        self, x: Tensor, target: Tensor | None = None, box: Tensor | None = None
    ) -> tuple[Tensor, dict[str, Tensor] | None]:
        """x (B, 2, R, R, R); target (B, R, R, R) occupancy; box (B, 24) true box latent (required with target
        when the config has a box part). Without a target: decode the mean latent."""
        c = self.config
        mean, logvar = self.encode(x)
        if target is None:
            return self.decode(mean), None
        nf = c.feature_size
        f_mean, f_logvar = mean[:, :nf], logvar[:, :nf]
        feats = f_mean + torch.randn_like(f_mean) * (0.5 * f_logvar).exp()  # reparameterised sample
        kl_dims = 0.5 * (f_mean.pow(2) + f_logvar.exp() - 1 - f_logvar)  # (B, F) analytic KL to N(0, I)
        # optional per-dim floor over the batch ("free bits"), else the plain ELBO's KL
        kl = kl_dims.mean(0).clamp(min=c.free_bits).sum() if c.free_bits > 0 else kl_dims.sum(1).mean()
        losses: dict[str, Tensor] = {}
        if c.box_size > 0:
            if box is None:
                raise ValueError("PSSNet with a box part needs the true box to train")
            b_mean, b_logvar = mean[:, nf:], logvar[:, nf:]
            nll = 0.5 * ((box - b_mean).pow(2) * (-b_logvar).exp() + b_logvar + math.log(2 * math.pi))
            losses["box"] = nll.sum(1).mean()
            teacher = box + torch.randn_like(box) * (c.box_teacher_noise * 2 / c.resolution)
            z = torch.cat([feats, teacher], 1)
        else:
            z = feats
        logits = self.decode(z)
        pw = torch.tensor(c.pos_weight, device=logits.device)
        bce = F.binary_cross_entropy_with_logits(logits, target.float(), pos_weight=pw, reduction="none")
        if c.surface_weight != 1.0:
            seen = (torch.cumsum(target.int(), dim=1) == 1) & target.bool()  # (B, R, R, R) first hits along +x
            bce = bce * (1 + (c.surface_weight - 1) * seen)
        losses["recon"] = bce.flatten(1).sum(1).mean()
        losses["kl"] = kl
        total = losses["recon"] + c.kl_weight * kl
        if "box" in losses:
            total = total + c.box_weight * losses["box"]
        losses["loss"] = total
        return logits, losses
