"""VAE_GAN: the paper's baseline shape network (after Wu et al. 2016, as in the authors' code).

The generator is PSSNet's encoder/decoder with no box part (the whole 200-d latent is features, KL on all of it);
a critic scores concat(known_occupied, known_free, occupancy) with four stride-2 convs. Losses follow the authors:
generator ELBO + 10000·(1 − mean D(fake)); critic 1 + mean(D(fake) − D(real)) + gradient penalty (weight 1);
Adam 1e-4 (G) and 5e-5 (D). Only the generator ships (`ShapeModel.net` is the inner PSSNet).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from server.nets.pssnet import PSSNet, PSSNetConfig


@dataclass
class GANConfig:
    critic_channels: tuple[int, ...] = (16, 32, 64, 128)  # authors' critic
    adversarial_weight: float = 10000.0  # authors' weight on (1 − D(fake)) against a voxel-sum ELBO
    gradient_penalty: float = 1.0
    lr_g: float = 1e-4
    lr_d: float = 5e-5
    # lazy regularisation (StyleGAN2, Karras et al. 2020): the penalty's double backward is most of a CPU critic
    # step, so take it on every k-th step only, weighted k; 1 is the authors' every step
    penalty_every: int = 1


CPU = PSSNetConfig(width=8, stem_stride=2, box_size=0, box_render=False)
CONFIGS: dict[str, PSSNetConfig] = {
    "tiny": PSSNetConfig(
        width=2, encoder_kernel=2, stem_stride=2, decoder_min_channels=2, box_size=0, box_render=False
    ),
    "cpu": CPU,
    "cpu_lazy": CPU,  # shipped aab_vae_gan: the cpu generator and critic, trained with GAN_CONFIGS' lazy penalty
    # the authors' pos_weight 1: under PSSNet's 3 a near-deterministic generator fills every voxel occupied with
    # probability > 1/4, so the occluded side overshoots. Tried on aab (docs/MODELS.md): the overshoot fell, the
    # mean-decode IoU too (0.574 -> 0.536); not shipped
    "cpu_balanced": replace(CPU, pos_weight=1.0),
    # shipped mug_vae_gan: the mug PSSNet's surface weighting (cpu_surface); a mug's few voxels are mostly its seen
    # surface, and the plain cpu_lazy recalled half of it (docs/MODELS.md)
    "cpu_lazy_surface": replace(CPU, surface_weight=4.0),
    "paper": PSSNetConfig(
        width=64, encoder_kernel=2, box_size=0, coord_channels=False, box_render=False, pos_weight=1.0
    ),
}


GAN_CONFIGS: dict[str, GANConfig] = {
    name: GANConfig(penalty_every=4) for name in ("cpu_lazy", "cpu_balanced", "cpu_lazy_surface")
}


def get_config(name: str) -> PSSNetConfig:
    if name not in CONFIGS:
        raise ValueError(f"unknown VAE_GAN config {name!r}; known: {sorted(CONFIGS)}")
    return PSSNetConfig.from_dict(CONFIGS[name].to_dict())


class Critic(nn.Module):
    """(B, 3, R, R, R) -> (B,) score in (0, 1)."""

    def __init__(self, channels: tuple[int, ...]) -> None:
        super().__init__()
        chans = [3, *channels]
        self.convs = nn.ModuleList(nn.Conv3d(a, b, 2, stride=2) for a, b in itertools.pairwise(chans))

    def forward(self, x: Tensor) -> Tensor:
        for conv in self.convs:
            x = F.leaky_relu(conv(x), 0.2)  # side halves each time
        return torch.sigmoid(x.float().mean((1, 2, 3, 4)))


class VAE_GAN(nn.Module):
    """Generator `vae` (a box-less PSSNet) and `critic`; encode/decode are the generator's."""

    def __init__(self, config: PSSNetConfig, gan: GANConfig | None = None) -> None:
        super().__init__()
        if config.box_size != 0:
            raise ValueError("VAE_GAN has no box part: use box_size=0")
        self.config = config
        self.gan = gan or GANConfig()
        self.vae = PSSNet(config)
        self.critic = Critic(self.gan.critic_channels)
        self.critic_steps = 0  # picks the steps that carry the lazy penalty

    def encode(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(B, 2, R, R, R) -> mean, logvar (B, L)."""
        return self.vae.encode(x)

    def decode(self, z: Tensor, box_grad_tau: float = 0.0) -> Tensor:
        """(B, L) -> logits (B, R, R, R)."""
        return self.vae.decode(z, box_grad_tau)

    def forward(self, x: Tensor, target: Tensor | None = None) -> tuple[Tensor, dict[str, Tensor] | None]:
        """The generator's losses (ELBO + adversarial); the critic's step is `critic_loss`."""
        logits, losses = self.vae(x, target)
        if losses is None:
            return logits, None
        fake = torch.cat([x, torch.sigmoid(logits)[:, None].to(x.dtype)], 1)
        adv = self.gan.adversarial_weight * (1 - self.critic(fake).mean())
        losses["adversarial"] = adv
        losses["loss"] = losses["loss"] + adv
        return logits, losses

    def critic_loss(
        self, x: Tensor, fake_occupancy: Tensor, real_occupancy: Tensor, penalty: bool = True
    ) -> dict[str, Tensor]:
        """x (B, 2, R, R, R); occupancies (B, R, R, R) in [0, 1]. WGAN-style loss, with the gradient penalty (times
        `penalty_every`) when `penalty`."""
        fake = torch.cat([x, fake_occupancy[:, None]], 1).detach()
        real = torch.cat([x, real_occupancy[:, None].to(x.dtype)], 1)
        d_fake, d_real = self.critic(fake), self.critic(real)
        loss = 1 + (d_fake - d_real).mean()
        out = {"d_real": d_real.mean(), "d_fake": d_fake.mean()}
        if penalty:
            a = torch.rand(x.shape[0], 1, 1, 1, 1, device=x.device, dtype=x.dtype)
            mix = (a * real + (1 - a) * fake).requires_grad_(True)
            (grad,) = torch.autograd.grad(self.critic(mix).sum(), mix, create_graph=True)
            out["gp"] = (grad.flatten(1).norm(dim=1) - 1).pow(2).mean()
            loss = loss + self.gan.gradient_penalty * self.gan.penalty_every * out["gp"]
        return {"critic": loss, **out}


def make_optimizers(net: VAE_GAN, args) -> dict[str, torch.optim.Optimizer]:
    """Adam for generator and critic at the authors' rates, scaled by args.lr / 1e-4 when args.lr differs."""
    scale = args.lr / net.gan.lr_g if args.lr else 1.0
    return {
        "g": torch.optim.Adam(net.vae.parameters(), lr=net.gan.lr_g * scale),
        "d": torch.optim.Adam(net.critic.parameters(), lr=net.gan.lr_d * scale),
    }


def train_step(net: VAE_GAN, opts: dict, batch, args, lr: float) -> dict[str, float]:
    """One generator step, then one critic step on the generator's new output; `lr` is the generator's scheduled
    rate."""
    x = batch.inputs()
    ratio = net.gan.lr_d / net.gan.lr_g
    for g in opts["g"].param_groups:
        g["lr"] = lr
    for g in opts["d"].param_groups:
        g["lr"] = lr * ratio
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
        logits, losses = net(x, batch.occupied)
    opts["g"].zero_grad(set_to_none=True)
    losses["loss"].backward()
    opts["g"].step()
    crit = net.critic_loss(
        x, torch.sigmoid(logits.detach()), batch.occupied, penalty=net.critic_steps % net.gan.penalty_every == 0
    )
    net.critic_steps += 1
    opts["d"].zero_grad(set_to_none=True)
    crit["critic"].backward()
    opts["d"].step()
    return {**{k: float(v.detach()) for k, v in losses.items()}, **{k: float(v.detach()) for k, v in crit.items()}}
