"""The bench commands' figures: every key the docs and the issue name, from a small run of the untrained tiny net.

Speed itself is never asserted here (a shared CI box makes timings noise); the benches print it side by side.
"""

from __future__ import annotations

import json

import pytest

from server.bench import decode_bench, format_decode, peak_sgemm, projection_bench
from server.bench_update import format_markdown, format_update, scaling_bench, update_bench


@pytest.fixture(autouse=True)
def _one_thread():
    import torch

    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def test_projection_bench_reports_flops_and_fraction_of_peak() -> None:
    said: list[str] = []
    r = projection_bench("tiny", particles=3, seed=0, threads=1, repeats=3, progress=said.append)
    assert len(said) == 5 and said[0].startswith("reference") and "run 3 of 3" in said[3]  # a minute, not silent
    for key in ("reference_s", "batched_s", "ratio", "agreement"):  # the keys scripts already read
        assert key in r
    runs = r["batched_all_s"]
    assert len(runs) == 3 and runs == sorted(runs) and r["batched_s"] == runs[1]  # the median counts
    assert r["model"].startswith("untrained tiny")
    assert r["batched_flops"] > 0 and r["peak_sgemm_flops_per_s"] > 0
    assert r["fraction_of_peak"] == pytest.approx(
        r["batched_flops"] / r["batched_s"] / r["peak_sgemm_flops_per_s"],
        rel=1e-2,  # batched_s is rounded
    )
    json.dumps(r)


@pytest.mark.parametrize("model", ["mug_overlap", "mug_overlap_7mm"])  # the 0.7 cm net gets a 0.7 cm frame
def test_decode_bench_times_both_paths_of_the_shipped_overlapping_net(model: str) -> None:
    r = decode_bench(model, particles=2, repeats=1, threads=1)
    assert r["model"] == model and r["sparse_levels"] == 4  # every level, the three 4³ ones included
    assert 0 < r["voxels"] < 64**3
    for path in ("dense", "sparse"):
        assert r[f"{path}_forward_s"] > 0 and r[f"{path}_forward_backward_s"] > 0
    assert r["forward_ratio"] > 0 and r["max_abs_diff"] < 1e-3  # the same logits, to float rounding
    assert "ratio (dense / sparse)" in format_decode(r)
    json.dumps(r)


def test_peak_sgemm_is_a_rate() -> None:
    assert peak_sgemm("cpu", n=128, repeats=1) > 1e6


def test_update_bench_medians_and_memory() -> None:
    said: list[str] = []
    r = update_bench("tiny", particles=20, objects=2, repeats=3, threads=1, progress=said.append)
    assert len(said) == 3 and "reference queries" in said[-1]
    assert r["kept"] > 0, "the reference Chamfer loop runs only over kept particles"
    assert len(r["update_all_s"]) == 3 and r["update_s"] > 0
    assert r["first_query_s"] > 0 and r["likelihood_s"] > 0
    mem = r["resident"]
    assert mem["total"] == mem["state"] + mem["constraints"] + mem["cache"] == r["resident_bytes"]
    assert mem["cache"] >= 2 * r["kept"] * 64**3 // 8  # packed bits of every kept particle of both objects
    assert r["likelihood_max_rel_diff"] < 1e-6  # the batched Chamfer is the reference's, to float rounding
    assert r["decode_voxels_differing"] <= 1e-5 * r["kept"] * 64**3  # the fast decode is the network's
    assert r["decode_reference_s"] > 0 and r["likelihood_reference_s"] > 0
    assert "resident" in format_update(r)
    json.dumps(r)


def test_scaling_bench_one_row_per_axis_value() -> None:
    r = scaling_bench("tiny", particles=(2, 3), resolutions=(32,), objects=(2,), threads=1)
    axes = [(row["axis"], row["particles"], row["resolution"], row["objects"]) for row in r["rows"]]
    assert axes == [
        ("particles", 2, 64, 1),
        ("particles", 3, 64, 1),
        ("resolution", 100, 32, 1),
        ("objects", 100, 64, 2),
    ]
    table = format_markdown(r, "clasp bench scaling --markdown")
    assert table.count("\n| ") == 1 + len(axes)  # header + one row each
    assert "clasp bench scaling --markdown" in table and r["machine"]["cpu"] in table
