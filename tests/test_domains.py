"""Domains: parsing, validation, JSON round trip, sampling bounds and reproducibility."""

import math

import jax
import numpy as np
import pytest

from tcrl_jax.envs import domains
from tcrl_jax.envs.domains import Domain


def test_parse_and_json_round_trip():
    domain = Domain.parse("hopper", "size.torso_geom=0.1, mass.thigh=1.2 damping.foot_joint=0.9")
    assert domain.size == {"torso_geom": 0.1}
    assert domain.mass == {"thigh": 1.2}
    assert Domain.from_json(domain.to_json()) == domain
    assert Domain.parse("hopper", "") == Domain("hopper")


@pytest.mark.parametrize("text, message", [
    ("mass.tors=1.2", "unknown body 'tors'"),
    ("friction.foot=1.2", "unknown geom 'foot'"),
    ("damping.knee=1.2", "unknown joint 'knee'"),
    ("size.floor=0.1", "unknown sized geom 'floor'"),
    ("mass.torso=0", "must be a positive"),
    ("inertia.torso=-1", "must be a positive"),
    ("size.torso_geom=-0.01", "must be a positive"),
    ("mass.torso=nan", "must be a positive"),
    ("weight.torso=1", "KIND.NAME=VALUE"),
    ("mass.torso=heavy", "is not a number"),
])
def test_bad_domains_are_refused_with_the_value_named(text, message):
    with pytest.raises(ValueError, match=message):
        Domain.parse("hopper", text)


def test_unknown_robot_lists_the_known_ones():
    with pytest.raises(ValueError, match="unknown environment 'hoppr'.*hopper"):
        Domain.parse("hoppr", "")


def test_params_round_trip():
    domain = Domain.parse("hopper", "size.thigh_geom=0.08,friction.foot_geom=0.7,mass.leg=1.3")
    back = domains.from_params("hopper", domains.to_params(domain))
    assert back.size == pytest.approx(domain.size)
    assert back.friction == pytest.approx(domain.friction)
    assert back.mass == pytest.approx(domain.mass)
    assert not back.inertia and not back.damping


def test_sampling_stays_in_bounds_and_is_reproducible():
    source = domains.to_params(Domain.parse("hopper", "mass.torso=2.0"))
    randomization = domains.Randomization()
    draw = jax.jit(lambda key: domains.sample(key, "hopper", source, randomization, 512))
    first, again, other = draw(jax.random.key(3)), draw(jax.random.key(3)), draw(jax.random.key(4))
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(again)):
        np.testing.assert_array_equal(a, b)
    assert not np.allclose(first.mass, other.mass)
    for kind, c in [("mass", 1.5), ("inertia", 1.5), ("friction", 1.5), ("damping", 1.3)]:
        ratio = np.asarray(getattr(first, kind)) / np.asarray(getattr(source, kind))
        assert ratio.min() >= 1 / c - 1e-6 and ratio.max() <= c + 1e-6, kind
        assert ratio.min() < 1 / c + 0.05 and ratio.max() > c - 0.05, kind  # spans the range
        # log-uniform: log-ratio has mean ~0
        assert abs(np.log(ratio[:, 1:]).mean()) < 0.05 * math.log(c) + 0.01
    np.testing.assert_array_equal(np.asarray(first.mass)[:, 0], 1.0)  # world body untouched
    offset = np.asarray(first.size) - np.asarray(source.size)
    assert np.abs(offset).max() <= 0.02 + 1e-7 and np.abs(offset).max() > 0.019


def test_sampling_only_the_chosen_kinds_and_one_scale_per_joint():
    ant = domains.to_params(Domain("ant"))
    names = domains.model_names("ant")
    drawn = domains.sample(jax.random.key(0), "ant", ant,
                           domains.Randomization(kinds=("damping",)), 8)
    np.testing.assert_allclose(drawn.mass, np.broadcast_to(ant.mass, drawn.mass.shape), rtol=1e-6)
    np.testing.assert_allclose(drawn.size, np.broadcast_to(ant.size, drawn.size.shape), rtol=1e-6)
    free_dofs = np.flatnonzero(np.array(names.dof_joint) == 0)
    assert len(free_dofs) == 6
    damping = np.asarray(drawn.damping)
    np.testing.assert_array_equal(damping[:, free_dofs], damping[:, free_dofs[:1]].repeat(6, 1))


@pytest.mark.parametrize("kwargs, message", [
    ({"mass_scale": 0.5}, "mass_scale=0.5 must be >= 1"),
    ({"size_delta": 0.05}, "makes torso_geom .* non-positive"),
    ({"size_delta": -1.0}, "size_delta=-1.0 must be >= 0"),
    ({"kinds": ("mass", "colour")}, "unknown randomized kind 'colour'"),
])
def test_bad_randomization_is_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        domains.Randomization(**kwargs).validate(Domain("hopper"))


def test_the_upper_corner_scales_every_randomized_parameter_to_its_range_end():
    source = Domain("hopper")
    ranges = domains.Randomization(kinds=("mass", "damping", "size"), mass_scale=1.4, damping_scale=1.2,
                           size_delta=0.01)
    corner = domains.to_params(ranges.upper_corner(source))
    base = domains.to_params(source)
    np.testing.assert_allclose(corner.mass, base.mass * [1, 1.4, 1.4, 1.4, 1.4])
    np.testing.assert_allclose(corner.damping, base.damping * 1.2)
    np.testing.assert_allclose(corner.size, base.size + 0.01)
    np.testing.assert_allclose(corner.inertia, base.inertia)  # not randomized
    np.testing.assert_allclose(corner.friction, base.friction)
