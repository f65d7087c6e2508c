"""SceneBelief end to end on the box model: methods, assignment, persistence, determinism, queries."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from belief_fakes import R, block, box_model, obj, world

from server.belief import SceneBelief, VoxelMismatch, make_settings

SETTINGS = make_settings("paper", lr=0.05)
# The prior box spans x ∈ [4, 8) (± one voxel per face): contact 4 voxels behind it, free space right behind that.
FAR_CONTACT = world(block(range(11, 13), range(7, 9), range(7, 9)))
FAR_FREE = world(block(range(14, R), range(R), range(R)))
TRUE_VOXELS = world(block([11], range(7, 9), range(7, 9)))


def scene(method: str = "clasp", n: int = 8, seed: int = 0, sharp: float = 1.5, **kw) -> SceneBelief:
    return SceneBelief(
        box_model(sharp=sharp),
        method,
        [obj("a")],
        num_particles=n,
        seed=seed,
        settings=kw.pop("settings", SETTINGS),
        **kw,
    )


def grids(s: SceneBelief, oid: str = "a") -> np.ndarray:
    return np.stack([g[oid] for _, g in s.samples()])


def test_clasp_explains_a_far_contact_and_respects_free_space() -> None:
    s = scene()
    free_mask = s.voxelize("a", FAR_FREE)
    contact = s.voxelize("a", FAR_CONTACT)
    assert not (grids(s) & contact).any()  # vision-only particles do not reach the contact
    r = s.update([FAR_FREE], [FAR_CONTACT])
    assert (r.particles_before, r.particles_after, r.projections_failed, r.empty) == (8, 8, 0, False)
    assert s.version == 1 and s.observations == 1
    g = grids(s)
    assert (g & contact).any(axis=(1, 2, 3)).all()
    assert not (g & free_mask).any()
    assert r.assignments == [["a"] * 8]


def test_accept_failed_keeps_failures_and_rejection_drops_them() -> None:
    tight = make_settings(SETTINGS, max_steps=2)  # two steps cannot reach the contact
    clasp = scene("clasp", settings=tight).update([FAR_FREE], [FAR_CONTACT])
    assert (clasp.particles_after, clasp.projections_failed, clasp.empty) == (0, 8, True)
    kept = scene("clasp_accept_failed", settings=tight).update([FAR_FREE], [FAR_CONTACT])
    assert (kept.particles_after, kept.projections_failed, kept.empty) == (8, 8, False)
    rej = scene("rejection")
    latents = rej._state.latents.copy()
    r = rej.update([FAR_FREE], [FAR_CONTACT])
    assert (r.particles_after, r.empty) == (0, True)
    np.testing.assert_array_equal(rej._state.latents, latents)  # rejection never projects


def test_rejuvenation_leaves_failed_projections_where_they_are() -> None:
    tight = make_settings(SETTINGS, max_steps=2)
    kept = [scene("clasp_accept_failed", settings=make_settings(tight, rejuvenate_steps=k)) for k in (0, 20)]
    for s in kept:
        assert s.update([FAR_FREE], [FAR_CONTACT]).projections_failed == 8
    np.testing.assert_array_equal(kept[0]._state.latents, kept[1]._state.latents)


def test_empty_belief_answers_every_query() -> None:
    s = scene("rejection")
    s.update([FAR_FREE], [FAR_CONTACT])
    assert s.samples() == [] and s.samples(5) == []
    assert s.particles_alive == 0
    assert not s.occupancy()["a"].any()
    assert s.likelihood({"a": TRUE_VOXELS}) == (0.0, [], float("inf"))
    assert s.information_gain([[FAR_CONTACT]]) == [(0.0, 0.0, [0, 0])]
    r = s.update([], [])  # still a valid update
    assert r.empty and s.version == 2


def test_rejection_keeps_particles_that_already_satisfy() -> None:
    s = scene("rejection")
    inside = world(block(range(5, 7), range(7, 9), range(7, 9)))
    r = s.update([world(block(range(12, R), range(R), range(R)))], [inside])
    assert r.particles_after == 8


def test_soft_rejection_falls_back_to_direct_editing_the_least_violating() -> None:
    s = scene("soft_rejection")
    w = {i: g["a"] for i, g in s.samples()}
    free_mask, contact = s.voxelize("a", FAR_FREE), s.voxelize("a", FAR_CONTACT)
    r = s.update([FAR_FREE], [FAR_CONTACT], true_contacts=[TRUE_VOXELS])
    # every particle violates (none reaches the contact); the fewest violations = 1 (the unexplained CHS) for
    # particles that also stay out of the free space, which all of them do here: all are edited back in
    assert r.particles_after == 8 and not r.empty
    assert s._state.edited.all()
    true_mask = s.voxelize("a", TRUE_VOXELS)
    for i, g in s.samples():
        assert (g["a"] & true_mask).sum() == true_mask.sum()  # true contact voxels added
        assert not (g["a"] & free_mask).any()  # known free removed
        assert ((g["a"] & ~true_mask) == (w[i] & ~free_mask & ~true_mask)).all()  # nothing else changed
    assert (grids(s) & contact).any(axis=(1, 2, 3)).all()


def test_soft_rejection_selects_only_the_fewest_violations() -> None:
    s = scene("soft_rejection", n=12, seed=3)
    # free space through the prior box's centre line: particles differ in how many free voxels they occupy
    free = world(block(range(0, R), [8], [8]))
    with torch.no_grad():
        w = torch.sigmoid(s.models[0].decode(torch.as_tensor(s._state.latents[0]))).numpy()
    mask = s.voxelize("a", free) | s.voxelize("a", FAR_FREE)
    before = {i: int((w[i][mask] > 0.4).sum()) for i in range(12)}  # "occupies" = W > δ
    r = s.update([free, FAR_FREE], [FAR_CONTACT], true_contacts=[TRUE_VOXELS])
    counts = {i: c + 1 for i, c in before.items()}  # +1: the unexplained contact
    best = min(counts.values())
    assert set(r.particles) == {i for i, c in counts.items() if c == best}


def test_direct_edit_never_drops_and_ood_resamples() -> None:
    d = scene("direct_edit")
    r = d.update([FAR_FREE], [FAR_CONTACT], true_contacts=[TRUE_VOXELS])
    assert r.particles_after == 8
    assert (grids(d) & d.voxelize("a", TRUE_VOXELS)).any(axis=(1, 2, 3)).all()
    # without true contacts direct edit adds the most likely CHS voxel instead
    d2 = scene("direct_edit")
    d2.update([FAR_FREE], [FAR_CONTACT])
    assert (grids(d2) & d2.voxelize("a", FAR_CONTACT)).sum(axis=(1, 2, 3)).min() >= 1
    # the robot then passes through the CHS's near half: what was added there goes, the far half explains it
    d2.update([TRUE_VOXELS], [])
    free, left = d2.constraints("a").robot_free, d2.voxelize("a", FAR_CONTACT) & ~d2.voxelize("a", TRUE_VOXELS)
    assert not (grids(d2) & free).any()
    assert (grids(d2) & left).any(axis=(1, 2, 3)).all()
    o = scene("ood")
    before = o._state.latents.copy()
    r = o.update([FAR_FREE], [FAR_CONTACT], true_contacts=[TRUE_VOXELS])
    assert r.particles_after == 8 and not np.array_equal(before, o._state.latents)


def test_direct_edit_without_true_contacts_adds_the_likeliest_chs_voxel() -> None:
    """The least change that explains a contact: the CHS voxel nearest the box (x = 3, before its face at 4), not
    the CHS's first voxel in index order (x = 1), which an edited grid's 0/1 values would give."""
    d = scene("direct_edit")
    d.update([], [world(block(range(1, 4), range(7, 9), range(7, 9)))])
    added = [int(np.unravel_index(v, (R, R, R))[0]) for i in range(8) for v in d._state.added[0][i]]
    assert added and set(added) == {3}, added


def test_an_update_past_its_work_bound_stops_and_applies_nothing() -> None:
    """Every projection counts, replenishment's refill rounds too: the check before the first step and two steps,
    for 8 particles, is CLASP's whole update here (every projection fails), and clasp_replenish's refills pass it."""
    from server.belief import WorkLimitExceeded

    tight = make_settings(SETTINGS, max_steps=2)
    assert scene("clasp", settings=tight).update([FAR_FREE], [FAR_CONTACT], max_work=24).particles_after == 0
    s = scene("clasp_replenish", settings=tight)
    latents, rng = s._state.latents.copy(), s.rng.bit_generator.state
    with pytest.raises(WorkLimitExceeded, match="passed 24 particle-steps"):
        s.update([FAR_FREE], [FAR_CONTACT], max_work=24)
    assert (s.version, s.contacts, s.rng.bit_generator.state) == (0, 0, rng)
    assert np.array_equal(s._state.latents, latents)
    assert s.update([FAR_FREE], [FAR_CONTACT]).particles_before == 8  # unbounded, the same update runs
    for method in ("direct_edit", "soft_rejection", "rejection"):  # their decodes count as well
        with pytest.raises(WorkLimitExceeded):
            scene(method).update([FAR_FREE], [FAR_CONTACT], max_work=1)


def test_replenish_keeps_the_belief_size() -> None:
    # particles drawn with a wide prior: some fail within 30 steps, replenishment redraws them
    s = SceneBelief(
        box_model(sharp=1.5, std=1.5),
        "clasp_replenish",
        [obj("a")],
        num_particles=10,
        seed=2,
        settings=make_settings(SETTINGS, max_steps=30),
    )
    c = SceneBelief(
        box_model(sharp=1.5, std=1.5),
        "clasp",
        [obj("a")],
        num_particles=10,
        seed=2,
        settings=make_settings(SETTINGS, max_steps=30),
    )
    rc = c.update([FAR_FREE], [FAR_CONTACT])
    rs = s.update([FAR_FREE], [FAR_CONTACT])
    assert 0 < rc.particles_after < 10, "the scenario must make some, not all, projections fail"
    assert rs.particles_after == 10  # what fresh prior draws could not fill, jittered survivor copies did
    contact, free = s.voxelize("a", FAR_CONTACT), s.voxelize("a", FAR_FREE)
    g = grids(s)
    assert (g & contact).any(axis=(1, 2, 3)).all() and not (g & free).any()


def test_ignore_prior_changes_the_settings() -> None:
    s = scene("clasp_ignore_prior", settings=make_settings(SETTINGS, rejuvenate_steps=5))
    assert s.settings[0].prior_mode == "none" and s.settings[0].rejuvenate_steps == 0
    assert s.summary()["objects"][0]["settings"]["prior_mode"] == "none"


def test_which_methods_update_as_clasp_does() -> None:
    """The switches that change CLASP's update only once something fails, or only with two objects; every other
    method, and the ablation that changes the settings, never shares CLASP's update."""
    from server.belief.methods import METHODS

    shares = {
        name: [spec.updates_as_clasp(failed, n) for failed in (False, True) for n in (1, 2)]
        for name, spec in METHODS.items()
    }
    assert shares.pop("clasp") == [True] * 4
    assert shares.pop("clasp_accept_failed") == shares.pop("clasp_replenish") == [True, True, False, False]
    assert shares.pop("clasp_no_disambiguation") == [True, False, True, False]
    assert all(v == [False] * 4 for v in shares.values()), shares  # ignore_prior, rejection, direct edit, OOD


def test_rejuvenation_samples_the_prior_restricted_to_the_constraints() -> None:
    """One contact voxel at x = 10 needs the box's high x face hi = 8 + 2 z[3] past its centre 10.5: z[3] ≥ 1.25,
    2.5 σ out in the prior N(0, 0.5²). The exact posterior is that normal truncated at 1.25, mean
    0.5 φ(2.5) / (1 − Φ(2.5)) = 1.411 and std 0.148, and leaves z[0] (the low x face, 6 voxels off) at N(0, 0.5²).
    Projection alone leaves every particle at the boundary, and its prior term shrinks z[0] towards the mean."""
    contact = world([[10, 8, 8]])

    def latents(steps: int) -> np.ndarray:
        s = scene(n=64, settings=make_settings(SETTINGS, rejuvenate_steps=steps))
        r = s.update([], [contact])
        assert r.particles_after == 64
        assert (grids(s) & s.voxelize("a", contact)).any(axis=(1, 2, 3)).all()  # every particle still explains it
        return s._state.latents[0]

    projected, moved = latents(0), latents(200)
    assert projected[:, 3].min() >= 1.25 and projected[:, 3].mean() < 1.3 and projected[:, 0].std() < 0.2
    assert moved[:, 3].min() >= 1.25 and 1.36 < moved[:, 3].mean() < 1.46 and 0.1 < moved[:, 3].std() < 0.2
    assert 0.35 < moved[:, 0].std() < 0.65


# --- multi-object assignment ------------------------------------------------------------------------------------
# Object a's grid spans world x ∈ [0, 0.16), b's x ∈ [0.08, 0.24); both prior boxes sit at their voxels x ∈ [4, 8):
# a's at world [0.04, 0.08), b's at [0.12, 0.16), which is a's voxels [12, 16).


def two_objects(method: str = "clasp", n: int = 16, settings=None) -> SceneBelief:
    return SceneBelief(
        box_model(sharp=1.5),
        method,
        [obj("a", 0.0), obj("b", 0.08)],
        num_particles=n,
        seed=0,
        settings=settings or make_settings(SETTINGS, max_steps=20),
    )


def test_assignment_excludes_objects_whose_grid_misses_the_contact() -> None:
    s = two_objects()
    r = s.update([], [world(block(range(4, 6), range(7, 9), range(7, 9)), 0.0)])  # a's box; outside b's grid
    assert {oid for per in r.assignments for oid in per} == {"a"}


def test_assignment_picks_only_objects_that_can_explain_the_contact() -> None:
    s = two_objects()
    # inside b's predicted box, 6+ voxels behind a's: a's projection cannot reach it in 20 steps, b's is satisfied
    r = s.update([], [world(block(range(5, 7), range(7, 9), range(7, 9)), 0.08)])
    assert r.particles_after == 16
    assert r.assignments == [["b"] * 16]
    assert s._state.feasible[0] == [1]


def test_replenish_never_drops_a_contact_no_object_could_explain_at_first() -> None:
    """Where every projection of an ambiguous contact fails, the refills must still be held to it: a refill left
    unassigned would survive without touching what the robot felt, and every later update would leave it so."""
    far = [world(block(range(9, 11), range(14, 16), range(14, 16)), 0.0)]  # in both grids, out of both boxes' reach
    s = two_objects("clasp_replenish", n=6, settings=make_settings(SETTINGS, max_steps=2))
    r = s.update([], far)
    assert r.particles_after == 0 and s._state.feasible[0] == []
    r = s.update([], [])  # the next update's refills are drawn again, and fail the contact again
    assert r.particles_after == 0 and s._state.assign[0].any(axis=1).all()


def test_ambiguous_contact_is_split_uniformly() -> None:
    s = two_objects(n=24)
    # world x ∈ [0.09, 0.11): a's voxels 9-10, b's voxels 1-2: both boxes must stretch 1-2 voxels to reach it
    r = s.update([], [world(block(range(9, 11), range(7, 9), range(7, 9)), 0.0)])
    chosen = r.assignments[0]
    assert set(chosen) == {"a", "b"}, chosen
    assert 4 <= chosen.count("a") <= 20
    nd = two_objects("clasp_no_disambiguation", n=6)
    r2 = nd.update([], [world(block(range(9, 11), range(7, 9), range(7, 9)), 0.0)])
    assert all(ids == ["a", "b"] for ids in r2.assignments_all[0])


def test_contact_outside_every_grid_is_left_unassigned() -> None:
    s = two_objects(n=4)
    r = s.update([], [np.array([[5.0, 5.0, 5.0]])])
    assert r.particles_after == 4 and r.assignments == [[None] * 4]


# --- persistence, determinism, atomicity --------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["clasp", "soft_rejection", "direct_edit", "clasp_replenish"])
def test_state_dict_round_trip_gives_identical_samples_and_updates(method: str) -> None:
    s = scene(method, n=6)
    s.update([FAR_FREE], [FAR_CONTACT], true_contacts=[TRUE_VOXELS])
    state = s.state_dict()
    json.dumps({k: v for k, v in state.items() if not isinstance(v, np.ndarray)})  # the rest is JSON-able
    t = SceneBelief.from_state(box_model(sharp=1.5), state)
    assert (t.version, t.observations, t.particles_alive) == (s.version, s.observations, s.particles_alive)
    for (i, g), (j, h) in zip(s.samples(), t.samples(), strict=True):
        assert i == j and np.array_equal(g["a"], h["a"])
    nxt = [world(block(range(0, 3), range(R), range(R)))]
    ra, rb = s.update(nxt, []), t.update(nxt, [])
    assert ra.particles == rb.particles
    np.testing.assert_array_equal(s._state.latents, t._state.latents)


def test_a_frame_at_another_voxel_than_the_network_is_refused() -> None:
    """A network trained at 2 cm draws its boxes in 2 cm voxels: in a 1 cm frame they would be half their size."""
    coarse = dataclasses.replace(box_model(sharp=1.5), voxel_size=0.02)
    with pytest.raises(VoxelMismatch, match="frame voxel 1 cm, but its network was trained at 2 cm"):
        SceneBelief(coarse, "clasp", [obj("a")], num_particles=2, settings=SETTINGS)
    with pytest.raises(VoxelMismatch):
        SceneBelief.from_state(coarse, scene(n=2).state_dict())


def test_same_seed_same_result_different_seed_different_draws() -> None:
    a, b, c = scene(seed=5), scene(seed=5), scene(seed=6)
    np.testing.assert_array_equal(a._state.latents, b._state.latents)
    assert not np.array_equal(a._state.latents, c._state.latents)
    ra, rb = a.update([FAR_FREE], [FAR_CONTACT]), b.update([FAR_FREE], [FAR_CONTACT])
    assert ra.particles == rb.particles
    np.testing.assert_array_equal(a._state.latents, b._state.latents)


def test_invalid_observation_leaves_the_belief_unchanged() -> None:
    s = scene()
    before = s.state_dict()
    bad = FAR_CONTACT.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError):
        s.update([FAR_FREE], [bad])
    with pytest.raises(ValueError):
        s.update([np.zeros((3, 2))], [])
    after = s.state_dict()
    assert after["version"] == 0 and after["rng"] == before["rng"]
    np.testing.assert_array_equal(after["latents"], before["latents"])


def test_backends_give_the_same_scene_update() -> None:
    ref = scene(settings=make_settings(SETTINGS, backend="reference"))
    bat = scene(settings=make_settings(SETTINGS, backend="batched"))
    ra, rb = ref.update([FAR_FREE], [FAR_CONTACT]), bat.update([FAR_FREE], [FAR_CONTACT])
    assert ra.particles == rb.particles
    truth = {"a": world(block(range(4, 12), range(4, 12), range(4, 12)))}
    _, cd_ref, _ = ref.likelihood(truth)
    _, cd_bat, _ = bat.likelihood(truth)
    np.testing.assert_allclose(cd_ref, cd_bat, rtol=0.05)


# --- queries --------------------------------------------------------------------------------------------------


def test_samples_are_cached_per_version_and_capped() -> None:
    s = scene()
    first = s.samples(3)
    assert len(first) == 3 and len(s.samples(100)) == 8 and s.samples(0) == []
    assert s.voxel_counts(3) == [[int(g["a"].sum())] for _, g in first] and len(s.voxel_counts(100)) == 8
    cache = s._cache
    s.occupancy()
    assert s._cache is cache  # queries between updates do not decode again
    s.update([FAR_FREE], [])
    assert s.samples(1)[0][0] == 0 and s._cache is not cache
    occ = s.occupancy()["a"]
    assert occ.dtype == np.float32 and occ.max() <= 1.0


def test_likelihood_is_mean_inverse_chamfer() -> None:
    s = scene()
    truth = {"a": world(block(range(4, 8), range(4, 12), range(4, 12)))}
    lik, cds, mean = s.likelihood(truth)
    assert len(cds) == 8 and mean == pytest.approx(np.mean(cds))
    assert lik == pytest.approx(np.mean(1 / np.asarray(cds)))
    # off-lattice truth (shifted by a third of a voxel) goes through the exact point path
    lik2, cds2, _ = s.likelihood({"a": truth["a"] + 0.0033})
    assert all(c2 > 0 for c2 in cds2) and np.isfinite(lik2)


def test_information_gain_over_particles() -> None:
    s = scene(n=8)
    inside = world(block([5], [8], [8]))
    nowhere = world(block([15], [0], [0]))
    (ig, p, hist), (ig2, p2, hist2) = s.information_gain([[inside], [nowhere, nowhere]])
    assert (ig, p, hist) == (0.0, 1.0, [8, 0])
    assert (ig2, p2, hist2) == (0.0, 0.0, [0, 0, 8])


def test_a_chs_emptied_by_later_free_space_stops_constraining() -> None:
    s = scene()
    s.update([FAR_FREE], [FAR_CONTACT])
    r = s.update([FAR_CONTACT], [])  # the robot later swept right through where it had felt the contact
    assert r.particles_after == 8 and not s.constraints("a").chs(0).any()


def test_a_contact_whose_object_lost_its_chs_to_later_free_space_is_assigned_again() -> None:
    """The CHS of a contact that reaches two grids can lose, to free space seen later, every voxel in the grid of
    the object a particle assigned it to. The contact is still felt: the other object must explain it now."""
    s = SceneBelief(box_model(sharp=1.5), "clasp", [obj("a", 0.0), obj("b", 0.12)], 12, seed=0, settings=SETTINGS)
    # world x 9-17: a's voxels 9-15 (a stretches to reach 9), b's voxels 0-5 (its box holds 4-5 as it is)
    r = s.update([], [world(block(range(9, 18), range(7, 9), range(7, 9)))])
    assert set(r.assignments[0]) == {"a", "b"}, r.assignments
    # then the robot sweeps world x 9-15: none of the contact is left in a's grid, b's box never reached there
    r = s.update([world(block(range(9, 16), range(7, 9), range(7, 9)))], [])
    assert not s.constraints("a").chs(0).any() and s.constraints("b").chs(0).any()
    assert r.particles_after == 12 and s._state.assign[0, :, 1].all() and not s._state.assign[0, :, 0].any()
    chs = s.constraints("b").chs(0)
    assert all((g["b"] & chs).any() for _, g in s.samples())


# --- a network per object -----------------------------------------------------------------------------------------


def small_box(**kw):
    """Another network: its prior box spans x ∈ [2, 5) of its object's grid (the default's [4, 8))."""
    return box_model(lo=(2, 2, 2), hi=(5, 8, 8), sharp=1.5, **kw)


def own_networks(settings=None, n: int = 6) -> SceneBelief:
    return SceneBelief(
        [box_model(sharp=1.5), small_box()], "clasp", [obj("a", 0.0), obj("b", 0.08)], n, seed=0, settings=settings
    )


def test_each_object_is_completed_by_its_own_network() -> None:
    s = own_networks(SETTINGS)
    x = {oid: np.concatenate([np.argwhere(g[oid]) for _, g in s.samples()])[:, 0].mean() for oid in ("a", "b")}
    assert x["a"] > 5.0 and x["b"] < 4.0, x
    state = s.state_dict()
    t = SceneBelief.from_state([box_model(sharp=1.5), small_box()], state)
    for (_, g), (_, h) in zip(s.samples(), t.samples(), strict=True):
        assert all(np.array_equal(g[o], h[o]) for o in ("a", "b"))


def test_each_object_projects_with_its_own_settings() -> None:
    # b's voxels 8-9 (world x 0.16-0.18) lie outside a's grid and 3-4 voxels past b's prior box: only b can explain it
    contact = world(block(range(8, 10), range(3, 5), range(3, 5)), 0.08)
    tight = make_settings(SETTINGS, max_steps=2)
    assert own_networks([SETTINGS, tight]).update([], [contact]).particles_after == 0
    r = own_networks([tight, SETTINGS]).update([], [contact])
    assert r.particles_after == 6 and r.assignments == [["b"] * 6]


def test_networks_of_one_scene_must_share_a_latent_size() -> None:
    wide = box_model(sharp=1.5)
    wide.encode = lambda occ, free: (torch.zeros(1, 7), torch.zeros(1, 7))
    with pytest.raises(ValueError, match="latent size"):
        SceneBelief([box_model(), wide], "clasp", [obj("a", 0.0), obj("b", 0.08)], 4, seed=0)
    with pytest.raises(ValueError, match="one per object"):
        SceneBelief([box_model()], "clasp", [obj("a", 0.0), obj("b", 0.08)], 4, seed=0)
