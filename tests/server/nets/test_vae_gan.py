"""VAE_GAN: the generator has PSSNet's interface, the critic trains with a gradient penalty."""

from __future__ import annotations

import torch

from server.data.aab import AABDataset
from server.nets.vae_gan import GAN_CONFIGS, VAE_GAN, get_config, make_optimizers, train_step


def test_shapes_and_one_training_step() -> None:
    torch.manual_seed(0)
    net = VAE_GAN(get_config("tiny"))
    batch = AABDataset(seed=1).batch(0, 2)
    mean, _ = net.encode(batch.inputs())
    assert mean.shape == (2, 200) and net.decode(mean).shape == (2, 64, 64, 64)
    args = type("A", (), {"lr": 1e-4, "bf16": False})()
    before = [p.detach().clone() for p in net.critic.parameters()]
    out = train_step(net, make_optimizers(net, args), batch, args, lr=1e-4)
    assert {"loss", "adversarial", "critic", "gp"} <= set(out)
    assert all(torch.isfinite(torch.tensor(v)) for v in out.values())
    assert any(not torch.equal(a, b) for a, b in zip(before, net.critic.parameters(), strict=True))


def test_lazy_penalty_only_on_every_kth_critic_step() -> None:
    torch.manual_seed(0)
    net = VAE_GAN(get_config("cpu_lazy"), GAN_CONFIGS["cpu_lazy"])
    batch = AABDataset(seed=1).batch(0, 2)
    args = type("A", (), {"lr": 1e-4, "bf16": False})()
    opts = make_optimizers(net, args)
    penalised = ["gp" in train_step(net, opts, batch, args, lr=1e-4) for _ in range(5)]
    assert penalised == [True, False, False, False, True]
