"""PSSNet: shapes, a backward pass, overfitting one batch, and the box latent's geometry."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from server.data.aab import AABDataset
from server.nets.pssnet import (
    CONFIGS,
    OverlapUp,
    PSSNet,
    PSSNetConfig,
    box_corners,
    box_extents,
    box_step,
    get_config,
    render_box,
    surface_moments,
)


@pytest.fixture(scope="module")
def batch():
    return AABDataset(seed=3).batch(0, 2)


def tiny() -> PSSNet:
    torch.manual_seed(0)
    return PSSNet(get_config("tiny"))


def test_shapes(batch) -> None:
    net = tiny()
    mean, logvar = net.encode(batch.inputs())
    assert mean.shape == logvar.shape == (2, 200)
    assert net.decode(mean).shape == (2, 64, 64, 64)
    logits, losses = net(batch.inputs())
    assert logits.shape == (2, 64, 64, 64) and losses is None
    logits, losses = net(batch.inputs(), batch.occupied, batch.box)
    assert set(losses) == {"loss", "recon", "kl", "box"}
    assert all(torch.isfinite(v) for v in losses.values())


def test_backward_reaches_every_parameter(batch) -> None:
    net = tiny()
    _, losses = net(batch.inputs(), batch.occupied, batch.box)
    losses["loss"].backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing


def test_decode_is_differentiable_in_the_box_part() -> None:
    """Projection moves the box corners through the decoder, so their gradient must not vanish."""
    net = tiny()
    lo, hi = torch.tensor([[20, 20, 20]]), torch.tensor([[30, 34, 38]])
    z = torch.cat([torch.zeros(1, 176), box_corners(lo, hi, 64)], 1).requires_grad_(True)
    net.decode(z)[0, 31, 25, 25].backward()  # just behind the back face
    assert z.grad[0, 176:].abs().sum() > 0


def test_box_grad_tau_keeps_the_decode_and_reaches_far_contacts() -> None:
    """The surrogate gradient changes no value, and it gives a voxel 8 voxels behind the back face a pull on the
    box that the sharp render (tau 0.5 voxel) has lost."""
    d = torch.linspace(-0.5, 0.5, 11, requires_grad=True)
    assert torch.equal(box_step(d, 0.03, 0.1), torch.sigmoid(d / 0.03))
    net = tiny()
    lo, hi = torch.tensor([[20, 20, 20]]), torch.tensor([[30, 34, 38]])
    grads = {}
    for g in (0.0, 4.0):
        z = torch.cat([torch.zeros(1, 176), box_corners(lo, hi, 64)], 1).requires_grad_(True)
        logits = net.decode(z, box_grad_tau=g)
        logits[0, 37, 25, 25].backward()  # 8 voxels behind the back face (x = 29)
        grads[g] = (logits.detach(), z.grad[0, 176:].abs().sum())
    assert torch.equal(grads[0.0][0], grads[4.0][0])
    assert grads[4.0][1] > 1e3 * grads[0.0][1]


def test_overfits_one_batch(batch) -> None:
    """Adam on one batch, with the sampling noise fixed so the objective is deterministic, keeps lowering it."""
    net = tiny()
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    history = []
    for _ in range(12):
        torch.manual_seed(1)  # same reparameterisation and teacher noise every step
        _, losses = net(batch.inputs(), batch.occupied, batch.box)
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
        history.append({k: float(v.detach()) for k, v in losses.items()})
    assert history[-1]["loss"] < 0.92 * history[0]["loss"]
    assert history[-1]["box"] < history[0]["box"] - 15  # the box head learns the batch's boxes
    assert all(a["loss"] > b["loss"] for a, b in itertools.pairwise(history))


def test_box_corners_round_trip_and_render(batch) -> None:
    lo, hi = box_extents(batch.box)
    corners = box_corners(((lo + 1) / 2 * 64).round().long(), ((hi + 1) / 2 * 64).round().long(), 64)
    assert torch.allclose(corners, batch.box, atol=1e-6)
    rendered = render_box(batch.box, 64, 0.5)[:, 0] > 0.5
    assert torch.equal(rendered, batch.occupied)  # the true box latent renders exactly the box


def test_named_configs() -> None:
    assert {"tiny", "cpu", "paper"} <= set(CONFIGS)
    n = sum(p.numel() for p in PSSNet(get_config("paper")).parameters())
    assert 20e6 < n < 25e6  # the authors' ≈22.5M
    with pytest.raises(ValueError, match="unknown PSSNet config"):
        get_config("huge")
    # a box size the decoder cannot read (its box is 8 corners × 3) is refused when the config is read, not at the
    # first decode of a loaded model
    for box_size in (12, 200):
        with pytest.raises(ValueError, match="box_size"):
            PSSNetConfig.from_dict({**get_config("tiny").to_dict(), "box_size": box_size})


def test_surface_weight_adds_the_seen_surface_voxels_loss_again(batch) -> None:
    """With surface_weight w, each voxel the camera would see first (the truth's first hit along +x) counts w times
    in the reconstruction loss, and no other voxel changes: the difference between two weights is (w - 1) times the
    loss over exactly those voxels."""
    recon = {}
    for w in (1.0, 4.0):
        cfg = get_config("tiny")
        cfg.surface_weight = w
        torch.manual_seed(0)
        net = PSSNet(cfg)
        torch.manual_seed(1)  # the same reparameterisation and teacher noise for both
        with torch.no_grad():  # only the loss's value is compared
            logits, losses = net(batch.inputs(), batch.occupied, batch.box)
        recon[w] = float(losses["recon"])
    seen = (torch.cumsum(batch.occupied.int(), dim=1) == 1) & batch.occupied.bool()
    assert seen.any()
    bce = torch.nn.functional.binary_cross_entropy_with_logits(
        logits, batch.occupied.float(), pos_weight=torch.tensor(cfg.pos_weight), reduction="none"
    )
    on_surface = float((bce * seen).flatten(1).sum(1).mean())
    assert recon[4.0] - recon[1.0] == pytest.approx(3.0 * on_surface, rel=1e-4)


def test_surface_moments_place_a_flat_face_exactly() -> None:
    """A face 10 voxels deep, spanning y 20..29 and z 30..49: the count and the coordinates' mean and spread come out
    exactly, in the [-1, 1] units of the box latent, and bf16 autocast does not round them."""
    occ = torch.zeros(2, 64, 64, 64, dtype=torch.bool)
    occ[0, 10, 20:30, 30:50] = True
    with torch.autocast("cpu", dtype=torch.bfloat16):
        m = surface_moments(occ)
    assert m.dtype == torch.float32
    centre = lambda i: (i + 0.5) / 32 - 1  # noqa: E731
    assert float(m[0, 0]) == pytest.approx(math.log(201) / math.log(64**3), rel=1e-6)
    assert m[0, 1:4].tolist() == pytest.approx([centre(10), centre(24.5), centre(39.5)], abs=1e-6)
    assert float(m[0, 4]) == pytest.approx(0.0, abs=1e-3)  # a flat face has no spread in depth
    assert float(m[0, 5]) == pytest.approx(float(torch.arange(10.0).std(correction=0)) / 32, rel=1e-4)
    assert torch.equal(m[1], torch.zeros(7))  # an empty view


def test_surface_moments_reach_the_encoder_head(batch) -> None:
    """With surface_moments the head has 7 more inputs, and the loss reaches their weights."""
    cfg = get_config("tiny")
    cfg.surface_moments = True
    torch.manual_seed(0)
    net = PSSNet(cfg)
    assert net.encoder.head.in_features == PSSNet(get_config("tiny")).encoder.head.in_features + 7
    x = batch.inputs()
    _, losses = net(x, batch.occupied, batch.box)
    losses["loss"].backward()
    assert net.encoder.head.weight.grad[:, -7:].abs().sum() > 0


def test_without_the_box_bias_the_logits_lose_exactly_the_scaled_box(batch) -> None:
    """box_bias=False keeps the rendered box as every stage's input but drops β(2·box − 1) from the output logits,
    with nothing left to train in its place."""
    torch.manual_seed(0)
    with_bias = PSSNet(get_config("tiny"))
    cfg = get_config("tiny")
    cfg.box_bias = False
    without = PSSNet(cfg)
    missing, unexpected = without.load_state_dict(with_bias.state_dict(), strict=False)
    assert not missing and not unexpected  # the same tensors; box_scale is a fixed 0 buffer here
    without.decoder.box_scale.zero_()
    assert "decoder.box_scale" not in dict(without.named_parameters())
    z, _ = with_bias.encode(batch.inputs())
    box = render_box(z[:, -24:], 64, cfg.box_tau)[:, 0]
    beta = with_bias.decoder.box_scale
    torch.testing.assert_close(without.decode(z), with_bias.decode(z) - beta * (2 * box - 1), rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize(("overlap", "cells"), [(0, range(1, 2)), (1, range(8, 9)), (3, range(9, 65))])
def test_overlap_levels_let_a_voxel_read_its_neighbouring_cells(overlap: int, cells: range) -> None:
    """In the 2×2×2 tree a fine voxel depends on its one 4³ ancestor cell alone; a 4³ kernel in the coarsest level
    makes it read the 2×2×2 cells nearest it too (what a thin wall across a cell border needs), and each further
    overlapping level widens that."""
    cfg = get_config("tiny")
    cfg.overlap_levels = overlap
    net = PSSNet(cfg)
    kept = {}
    net.decoder.fc.register_forward_hook(lambda _m, _i, out: kept.setdefault("fc", out.retain_grad() or out))
    net.decode(torch.randn(1, 200))[0, 21, 30, 42].backward()  # inside cell (1, 1, 2) of 4³, off its centre
    grad = kept["fc"].grad.view(net.decoder.chans[0], 4, 4, 4).abs().sum(0)
    assert int((grad > 0).sum()) in cells
    assert grad[1, 1, 2] > 0


def test_decoder_width_and_overlap_configs() -> None:
    wide, overlap = PSSNet(get_config("cpu_surface_wide")), PSSNet(get_config("cpu_surface_overlap"))
    assert wide.decoder.chans == [128, 64, 32, 16, 1] and wide.encoder.config.width == 8
    assert [up.kernel_size for up in overlap.decoder.ups] == [(4, 4, 4)] * 3 + [(2, 2, 2)]
    assert overlap.decode(torch.zeros(2, 200)).shape == (2, 64, 64, 64)
    cfg = get_config("tiny")
    cfg.overlap_levels = 5
    with pytest.raises(ValueError, match="overlap_levels"):
        PSSNet(cfg)


def test_overlap_up_is_a_plain_transposed_conv_on_channels_last_input() -> None:
    """OverlapUp only changes the input's memory layout; its output and input gradient are the library conv's."""
    torch.manual_seed(0)
    up = OverlapUp(5, 3)
    plain = torch.nn.ConvTranspose3d(5, 3, 4, stride=2, padding=1)
    plain.load_state_dict(up.state_dict())
    x = torch.randn(2, 5, 4, 4, 4, requires_grad=True)
    y = up(x)
    assert y.shape == (2, 3, 8, 8, 8)
    torch.testing.assert_close(y, plain(x))
    (g,) = torch.autograd.grad(y.square().sum(), x)
    (g_plain,) = torch.autograd.grad(plain(x).square().sum(), x)
    torch.testing.assert_close(g, g_plain)
