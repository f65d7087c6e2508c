"""server.eval.config and networks: which network each scene, object and variant is replayed with."""

from __future__ import annotations

import pytest

from server.eval.config import SCENE_MODELS, VAE_GAN_VARIANT, VARIANTS, EvalConfig, quick_config
from server.eval.networks import resolve
from server.eval.results import variant_of


def test_the_scene_table_covers_every_scene_and_variant_family() -> None:
    from sim_driver.world import SCENES

    assert set(SCENE_MODELS) == set(SCENES)
    assert VARIANTS[VAE_GAN_VARIANT].method == "clasp" and VARIANTS[VAE_GAN_VARIANT].family == "vae_gan"


def test_networks_resolve_shipped_then_fallback_else_missing() -> None:
    full = EvalConfig()
    assert resolve(full, "deep_box", "pssnet", {"aab"}).name == "aab"
    assert resolve(full, "deep_box", "vae_gan", {"aab"}) is None, "no VAE_GAN shipped: the row is missing"
    fallback = resolve(quick_config(), "deep_box", "vae_gan", set())
    assert fallback is not None and fallback.untrained and fallback.wanted == "aab_vae_gan"
    assert resolve(EvalConfig(pssnet_model="tiny"), "mug", "pssnet", set()).name == "tiny"


def test_multi_resolves_each_object_to_its_own_kind_of_network() -> None:
    full = EvalConfig()
    pssnet = resolve(full, "multi", "pssnet", {"aab", "mug_overlap_7mm"})
    assert pssnet.label == "aab+mug_overlap_7mm" and pssnet.for_objects(["box", "mug"]) == ["aab", "mug_overlap_7mm"]
    vae_gan = resolve(full, "multi", "vae_gan", {"aab_vae_gan", "mug_7mm_vae_gan"})
    assert vae_gan.label == "aab_vae_gan+mug_7mm_vae_gan" and variant_of("clasp", vae_gan.label) == VAE_GAN_VARIANT
    assert resolve(full, "multi", "pssnet", {"aab"}) is None, "the mug's network is missing: so is the row"
    one = resolve(EvalConfig(pssnet_model="aab"), "multi", "pssnet", {"aab"})
    assert one.label == "aab" and one.for_objects(["box", "mug"]) == ["aab", "aab"], "an override names every object's"


def test_config_rejects_unknown_names() -> None:
    with pytest.raises(ValueError, match="unknown scenes"):
        EvalConfig(scenes=("kitchen",))
    with pytest.raises(ValueError, match="unknown methods"):
        EvalConfig(variants=("magic",))
    with pytest.raises(ValueError, match="must end in vae_gan"):
        EvalConfig(vae_gan_model="mug_overlap")
    with pytest.raises(ValueError, match="names a VAE_GAN"):
        EvalConfig(pssnet_model="mug_vae_gan")
    with pytest.raises(ValueError, match="unknown sensor"):
        EvalConfig(sensor="sonar")
