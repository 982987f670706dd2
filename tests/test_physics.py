"""Domain batches: MuJoCo's own compiler is the reference for every changed field."""

import warnings
import xml.etree.ElementTree as ElementTree

import mujoco
import numpy as np
import pytest

from tcrl_jax import config as config_lib
from tcrl_jax.envs import domains as domains_lib
from tcrl_jax.envs import physics, registry
from tcrl_jax.envs.domains import Domain


def _compile_edited_xml(robot: str, geom: str, radius: float) -> mujoco.MjModel:
    """Edit the radius in the XML text itself and let MuJoCo compile it."""
    root = ElementTree.fromstring(physics._source_xml(robot))
    node = next(g for g in root.iter("geom") if g.get("name") == geom)
    sizes = node.get("size").split()
    node.set("size", " ".join([repr(radius), *sizes[1:]]))
    return mujoco.MjModel.from_xml_string(ElementTree.tostring(root, encoding="unicode"))


def test_geometry_change_matches_mujoco_compiling_the_edited_xml():
    batch = physics.build_batch([Domain("hopper"), Domain.parse("hopper", "size.thigh_geom=0.1")])
    reference = _compile_edited_xml("hopper", "thigh_geom", 0.1)
    thick = batch.domain_model(1)
    for field in ("body_mass", "body_inertia", "body_subtreemass", "body_invweight0",
                  "dof_invweight0", "geom_size", "geom_rbound"):
        np.testing.assert_allclose(np.asarray(getattr(thick, field)), getattr(reference, field),
                                   rtol=1e-5, err_msg=field)
    source = batch.domain_model(0)
    assert float(thick.body_mass[2]) > 3 * float(source.body_mass[2])  # the thigh
    # brax's own copies of mass and inertia follow
    np.testing.assert_allclose(np.asarray(thick.link.inertia.mass), reference.body_mass[1:],
                               rtol=1e-5)


def _capsule_volume(radius: float, half_length: float) -> float:
    return np.pi * radius ** 2 * 2 * half_length + 4 / 3 * np.pi * radius ** 3


def test_halfcheetah_total_mass_is_the_sources_and_thicker_limbs_weigh_more():
    """brax's half_cheetah.xml sets its total mass to 14 (a compiler attribute MuJoCo
    deprecates): the source domain must equal MuJoCo's compile of that XML, and a thicker
    torso must add mass at the source's density rather than take it from the legs."""
    reference = mujoco.MjModel.from_xml_string(physics._source_xml("halfcheetah"))
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*settotalmass")  # none from our compile
        source = physics.compile_domain(Domain("halfcheetah"))
        thick = physics.compile_domain(Domain.parse("halfcheetah", "size.torso=0.092"))
    for field in ("body_mass", "body_inertia", "body_subtreemass", "body_invweight0",
                  "dof_invweight0", "dof_M0"):
        np.testing.assert_allclose(getattr(source, field), getattr(reference, field),
                                   rtol=1e-9, atol=1e-12, err_msg=field)
    for field in ("meaninertia", "meanmass"):  # the compiler's, after its mass scaling
        np.testing.assert_allclose(getattr(source.stat, field), getattr(reference.stat, field),
                                   rtol=1e-9, err_msg=field)
    torso_body = reference.body("torso").id
    np.testing.assert_allclose(np.delete(thick.body_mass, torso_body),
                               np.delete(reference.body_mass, torso_body), rtol=1e-9)
    # the torso body holds the torso and head capsules; only the torso's radius doubles
    torso, head = (reference.geom(name).id for name in ("torso", "head"))
    volume = {g: _capsule_volume(*reference.geom_size[g][:2]) for g in (torso, head)}
    thick_volume = _capsule_volume(0.092, reference.geom_size[torso][1]) + volume[head]
    np.testing.assert_allclose(thick.body_mass[torso_body] / reference.body_mass[torso_body],
                               thick_volume / (volume[torso] + volume[head]), rtol=1e-9)


def test_scales_apply_to_compiled_fields_and_derived_constants():
    domain = Domain.parse("hopper", "mass.torso=2,inertia.leg=0.5,friction.foot_geom=0.7,"
                                    "damping.foot_joint=1.2")
    model = physics.build_batch([domain]).domain_model(0)
    source = physics.compile_domain(Domain("hopper"))
    np.testing.assert_allclose(np.asarray(model.body_mass), source.body_mass * [1, 2, 1, 1, 1],
                               rtol=1e-6)
    np.testing.assert_allclose(np.asarray(model.body_inertia)[3], source.body_inertia[3] * 0.5,
                               rtol=1e-6)
    np.testing.assert_allclose(np.asarray(model.geom_friction)[4],
                               source.geom_friction[4] * [0.7, 1, 1], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(model.dof_damping)[5], source.dof_damping[5] * 1.2,
                               rtol=1e-6)
    # subtree masses: recomputed, equal to a plain loop over the tree
    mass = np.asarray(model.body_mass)
    subtree = mass.copy()
    for body in range(len(mass) - 1, 0, -1):
        subtree[source.body_parentid[body]] += subtree[body]
    np.testing.assert_allclose(np.asarray(model.body_subtreemass), subtree, rtol=1e-5)


def test_mass_and_inertia_scales_match_mujoco_compiling_a_denser_geom():
    """Doubling a body's mass and inertia is doubling its geom's density in the XML: MuJoCo's
    compile of that XML is the reference for the derived constants and the statistics."""
    root = ElementTree.fromstring(physics._source_xml("hopper"))
    next(g for g in root.iter("geom") if g.get("name") == "torso_geom").set("density", "2000")
    reference = mujoco.MjModel.from_xml_string(ElementTree.tostring(root, encoding="unicode"))
    model = physics.compile_domain(Domain.parse("hopper", "mass.torso=2,inertia.torso=2"))
    for field in ("body_mass", "body_inertia", "body_subtreemass", "body_invweight0",
                  "dof_invweight0", "dof_M0"):
        np.testing.assert_allclose(getattr(model, field), getattr(reference, field),
                                   rtol=1e-9, atol=1e-12, err_msg=field)
    for field in ("meaninertia", "meanmass"):
        np.testing.assert_allclose(getattr(model.stat, field), getattr(reference.stat, field),
                                   rtol=1e-9, err_msg=field)
    assert model.stat.meanmass > physics.compile_domain(Domain("hopper")).stat.meanmass


@pytest.mark.parametrize("robot", sorted(registry.ROBOTS))
def test_every_robots_default_authorized_domain_and_scaled_domains_batch(robot):
    """halfcheetah's authorized fine-tune once failed here, after its source stage: the
    statistics of its settotalmass-scaled model differed from the environment's."""
    authorized = config_lib.parse_overrides([f"env={robot}"]).authorized_domain()
    heavier_torso = Domain(robot, mass={domains_lib.model_names(robot).bodies[1]: 1.3})
    batch = physics.build_batch([Domain(robot), authorized, heavier_torso])
    assert batch.num_domains == 3
    assert ".body_mass" in batch.leaves and ".stat.meaninertia" in batch.leaves


def test_only_differing_leaves_are_batched():
    batch = physics.build_batch([Domain("hopper"), Domain.parse("hopper", "friction.foot_geom=0.5")])
    assert sorted(batch.leaves) == [".geom_friction"]
    assert batch.leaves[".geom_friction"].shape == (2, 5, 3)
    assert physics.build_batch([Domain("hopper")] * 3).leaves == {}
    model, in_axes = batch.batched_model()
    assert in_axes.geom_friction == 0 and in_axes.body_mass is None
    assert model.geom_friction.shape == (2, 5, 3) and model.body_mass.shape == (5,)


def test_domains_of_two_robots_cannot_share_a_batch():
    with pytest.raises(ValueError, match="different robots.*walker2d"):
        physics.build_batch([Domain("hopper"), Domain("walker2d")])
    with pytest.raises(ValueError, match="at least one domain"):
        physics.build_batch([])


def test_concatenated_batches_equal_the_batch_of_all_their_domains():
    first = [Domain("hopper"), Domain.parse("hopper", "mass.torso=2.0")]
    second = [Domain.parse("hopper", "size.thigh_geom=0.10"),
              Domain.parse("hopper", "friction.foot_geom=0.4")]
    joined = physics.concat_batches(physics.build_batch(first), physics.build_batch(second))
    whole = physics.build_batch(first + second)
    assert joined.num_domains == 4 and sorted(joined.leaves) == sorted(whole.leaves)
    for path, leaf in whole.leaves.items():
        np.testing.assert_array_equal(joined.leaves[path], leaf, err_msg=path)
    assert physics.concat_batches(physics.build_batch([Domain("hopper")]),
                                  physics.build_batch([Domain("hopper")])).leaves == {}
    with pytest.raises(ValueError, match="walker2d"):
        physics.concat_batches(physics.build_batch(first),
                               physics.build_batch([Domain("walker2d")]))
