"""server.eval.results: pooled and paired statistics over results.csv."""

from __future__ import annotations

from pathlib import Path

import pytest

from server.eval.config import VAE_GAN_VARIANT
from server.eval.results import FINAL, Pair, paired, read_results

from .eval_helpers import write_csv


def test_results_pool_valid_particles_and_keep_empties_out_of_means(tmp_path: Path) -> None:
    p = tmp_path / "results.csv"
    write_csv(
        p,
        [
            # scene, trial, method, network, observation, contacts, particle, chamfer, chamfer_paper, valid
            ("deep_box", 0, "clasp", "aab", 0, 0, 0, 0.02, 0.01, 1),
            ("deep_box", 0, "clasp", "aab", 0, 0, 1, "inf", "inf", 1),
            ("deep_box", 0, "clasp", "aab", 1, 1, 0, 0.01, 0.005, 1),
            ("deep_box", 0, "clasp", "aab", 1, 1, 1, "", "", 0),
            ("deep_box", 1, "clasp", "aab", 0, 0, 0, 0.04, 0.02, 1),
            ("deep_box", 1, "clasp", "aab", 0, 0, 1, 0.04, "inf", 1),
            ("deep_box", 0, "clasp", "aab_vae_gan", 0, 0, 0, 0.03, 0.01, 1),
            ("deep_box", 0, "clasp", "aab_vae_gan", 0, 0, 1, "", "", 0),
        ],
    )
    r = read_results(p)
    assert r.particles == 2 and r.trials["deep_box"] == {0, 1}
    assert r.variants("deep_box") == ["clasp", VAE_GAN_VARIANT]
    c0 = r.cell("deep_box", "clasp", 0)
    assert c0.mean() == pytest.approx((0.02 + 0.04 + 0.04) / 3) and c0.empties() == 1
    assert c0.mean("chamfer_paper") == pytest.approx((0.01 + 0.02) / 2)  # a pooled grid with nothing left: out
    assert c0.survivors() == 1.0
    # likelihood: trial 0 = (1/0.02 + 0) / 2 valid, trial 1 = 1/0.04; averaged over trials
    assert c0.likelihood() == pytest.approx(((50 + 0) / 2 + 25) / 2)
    # final: trial 0 ends at obs 1, trial 1 at obs 0
    fin = r.cell("deep_box", "clasp", FINAL)
    assert sorted(fin.values()) == pytest.approx([0.01, 0.04, 0.04])
    assert fin.survivors() == pytest.approx((0.5 + 1.0) / 2)
    assert r.pooled("deep_box", "clasp", 1).values() == [0.01]
    assert r.contacts_label("deep_box", FINAL) == "0–1"


def test_paired_means_weigh_trials_alike_where_pooling_weighs_survivors(tmp_path: Path) -> None:
    """`few` keeps 1 particle of the hard trial (CD 4 cm) and all of the easy one (1 cm); `all` keeps every one,
    at the same distances. Pooled, `few` looks better only for having less of the hard trial in its mean."""
    rows = []
    for method, hard_kept in (("few", 1), ("all", 4)):
        for trial, cd, kept in ((0, 0.04, hard_kept), (1, 0.01, 4)):
            rows += [("deep_box", trial, method, "aab", 0, 0, i, cd, cd, int(i < kept)) for i in range(4)]
    write_csv(tmp_path / "results.csv", rows)
    r = read_results(tmp_path / "results.csv")
    few, every = r.cell("deep_box", "few", 0), r.cell("deep_box", "all", 0)
    assert few.mean() == pytest.approx((0.04 + 4 * 0.01) / 5) and every.mean() == pytest.approx(0.025)
    pair = paired(few, every)
    assert (pair.a, pair.b, pair.trials) == pytest.approx((0.025, 0.025, 2))
    assert pair.signs() == (0, 2, 0)  # the same shapes in both trials: a tie, not a gap
    assert Pair(0.0, 0.0, (-1e-4, 0.0, 2e-4, 3e-4)).signs() == (1, 1, 2)
    assert paired(few, None) is None
