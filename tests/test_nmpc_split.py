"""The rollout's stage split at its costate (companion.nmpc.split): the same values in fewer operations."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from companion import model
from companion.config import override_vehicle
from companion.nmpc.problem import PARAMETER_SIZE, build_problem
from companion.nmpc.split import split_at
from firmware_bridge.rotations import quaternion_from_euler

RNG = np.random.default_rng(20261224)


def _operations(fn: ca.Function) -> int:
    return sum(fn.instruction_id(k) not in (ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST) for k in range(fn.n_instructions()))


def _points(nx: int, count: int):
    for _ in range(count):
        x = np.zeros(nx)
        x[: model.STATE_SIZE] = model.hover_state(RNG.normal(0, 0.2, 3))
        x[model.VELOCITY] = RNG.normal(0, 0.5, 3)
        x[model.QUATERNION] = quaternion_from_euler(*RNG.normal(0, 0.5, 3))
        # rates from hover to past the gyro limit: the rate penalty's tanh on both its branches
        x[model.RATE] = RNG.normal(0, 1, 3) * RNG.choice([0.1, 5.0, 40.0])
        x[model.STATE_SIZE:] = RNG.uniform(0.2, 9, nx - model.STATE_SIZE)
        v = np.concatenate([RNG.uniform(0.2, 9, 4), RNG.uniform(0.1, 4, 4), RNG.uniform(0.01, 2, 4)])
        lmd = RNG.normal(0, 100, nx)
        p = RNG.uniform(-1, 1, PARAMETER_SIZE)
        p[0:4] = RNG.uniform(0, 1, 4)  # effectiveness
        p[19] = RNG.uniform(0.6, 1.2)  # mass, kg
        yield x, v, lmd, p


@pytest.mark.parametrize("motor_lag_s", [0.0, 0.03], ids=["13 states", "17 states"])
def test_the_split_stage_gives_f_and_the_hamiltonians_gradient_to_the_bit(vehicle, controller_config, motor_lag_s):
    v_cfg = override_vehicle(vehicle, {"motor_time_constant_s": motor_lag_s}, "test")
    prob = build_problem(v_cfg, controller_config)
    for x, v, lmd, p in _points(prob.state_size, 100):
        xdot, aux = prob.stage_forward(x, v, p)
        h_x, h_u = prob.stage_backward(aux, x, v, lmd, p)
        ref_x, ref_v = prob.hxu(x, v, lmd, p)
        assert np.array_equal(np.asarray(xdot), np.asarray(prob.f(x, v, p)))
        assert np.array_equal(np.asarray(h_x), np.asarray(ref_x))
        assert np.array_equal(np.asarray(h_u).ravel(), np.asarray(ref_v).ravel()[:4])
    assert prob.aux_size == prob.stage_forward.nnz_out(1)


def test_the_split_stage_costs_fewer_operations_than_f_and_hxu(vehicle, controller_config):
    prob = build_problem(vehicle, controller_config)
    split = _operations(prob.stage_forward) + _operations(prob.stage_backward)
    assert split < 0.9 * (_operations(prob.f) + _operations(prob.hxu))


def test_the_backward_part_reads_no_value_it_could_have_been_given():
    x, lmd = ca.SX.sym("x", 2), ca.SX.sym("lmd", 2)
    y = ca.sin(x[0]) * ca.cos(x[1])  # independent of lmd: computed once, forward
    fn = ca.Function("g", [x, lmd], [lmd[0] * y + lmd[1] * y * y, y])
    forward, backward, size = split_at(fn, 1, [x[0] + x[1]], [x, lmd], "g")
    assert not any(backward.instruction_id(k) in (ca.OP_SIN, ca.OP_COS) for k in range(backward.n_instructions()))
    (s, aux) = forward([0.3, -1.2])
    assert float(s) == pytest.approx(-0.9)
    for point in ([0.3, -1.2], [2.0, 0.5]):
        (s, aux) = forward(point)
        out = backward(aux, point, [0.7, -2.0])
        ref = fn(point, [0.7, -2.0])
        assert all(float(a) == float(b) for a, b in zip(out, ref))
    assert size >= 1


def test_an_operation_the_split_does_not_know_is_named():
    x, lmd = ca.SX.sym("x"), ca.SX.sym("lmd")
    fn = ca.Function("h", [x, lmd], [lmd * ca.atan2(x, 2.0)])
    with pytest.raises(ValueError, match=r"split_at\(h\): operation atan2 at instruction \d+ is not supported"):
        split_at(fn, 1, [x], [x, lmd], "h")
