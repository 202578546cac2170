"""String-held starts (vitraj.dynamics.holding): placements against closed-form statics
on the 2-D arm, force and moment balance on the 3-D marionette, the reasons a pose
cannot be held, and stability against simulation."""

from pathlib import Path

import numpy as np
import pytest

from vitraj.animation import desired_trajectory, load_mapping, read_animation
from vitraj.dynamics.holding import hold_pose, hold_start, string_geometry
from vitraj.dynamics.strings import world_points
from vitraj.dynamics.vi import MidpointVI, static_equilibrium
from vitraj.model.files import load_model

from .test_animation_keyframes import _string_holding_the_arm

MODELS = Path(__file__).resolve().parents[1] / "models"


@pytest.fixture(scope="module")
def arm():
    return load_model(MODELS / "marionette_arm.toml")


@pytest.fixture(scope="module")
def puppet():
    return load_model(MODELS / "marionette3d.toml")


def _hand(pose):
    s, e = pose
    return np.array([0.25 * np.sin(s) + 0.2577 * np.sin(s + e), -0.25 * np.cos(s) - 0.2577 * np.cos(s + e)])


@pytest.mark.parametrize("pose", [(0.1, 0.6), (1.2, 1.6), (0.45, 1.5), (0.0, 0.3)])
def test_arm_placement_is_the_closed_form_torque_balance(arm, pose):
    # the hand force F = J^-T dV/dq must pull up (F_y > 0): the string lies along F, its
    # origin where that line meets the bar (y = 2), its tension |F|
    F, origin = _string_holding_the_arm(*pose)
    assert F[1] > 0
    h = hold_pose(arm, np.array([*pose, 0.0, 0.0]), margin=0.1)
    assert h.exact and h.held and h.stable and not h.unheld and not h.pose_change
    np.testing.assert_allclose(h.q[:2], pose, atol=1e-12)
    assert h.q[2] == pytest.approx(origin[0], abs=1e-9)                                  # string_x
    assert h.q[3] == pytest.approx(np.linalg.norm(origin - _hand(pose)), abs=1e-9)      # string_length
    assert h.tensions["string"] == pytest.approx(np.linalg.norm(F), rel=1e-9)
    assert h.residual < 1e-9 and "held as it is" in h.message


def test_arm_pose_that_needs_a_pushing_string(arm):
    # a nearly straight arm: F_y < 0, only a string pushing down from the bar could hold it
    F, _ = _string_holding_the_arm(0.2, 0.05)
    assert F[1] < 0
    h = hold_pose(arm, np.array([0.2, 0.05, 0.0, 0.0]), margin=0.1)
    assert not h.exact
    assert {u.config for u in h.unheld} == {"shoulder", "elbow"}
    assert all("would have to push: string" in u.reason for u in h.unheld)
    assert "no placement of strings pulling >= 0.1 N holds the desired pose" in h.message
    # the unbalanced torques are those of the arm's gravity at the desired pose less what
    # a pulling string can do: the elbow's is the larger
    assert abs(h.unheld[0].residual) > abs(h.unheld[1].residual) and h.unheld[0].config == "elbow"
    # the nearest pose it does hold is a true equilibrium of the model with that placement,
    # one the closed form says a string from above holds, with the tension asked for
    assert h.held and h.stable and h.tensions["string"] >= 0.1 * (1 - 1e-6)
    q, _ = static_equilibrium(arm, h.q)
    np.testing.assert_allclose(q, h.q, atol=1e-8)
    F2, origin2 = _string_holding_the_arm(*h.q[:2])
    assert F2[1] > 0 and h.q[2] == pytest.approx(origin2[0], abs=1e-6)
    # fix_pose: the strings alone cannot do it, and nothing moves
    f = hold_pose(arm, np.array([0.2, 0.05, 0.0, 0.0]), margin=0.1, fix_pose=True)
    assert not f.held and not f.pose_change and "the pose was not moved" in f.message


def test_arm_unstable_balance_and_the_nearest_stable_one(arm):
    # elbow bent backwards: a pulling string balances it, but a push makes it fold
    q_des = np.array([0.3, -0.6, 0.0, 0.0])
    u = hold_pose(arm, q_des, margin=0.1, stable_only=False)
    assert u.exact and u.held and not u.stable and u.stiffness < -0.5
    s = hold_pose(arm, q_des, margin=0.1)
    assert s.held and s.stable and s.stiffness >= 1e-4 and s.pose_change
    assert "unstable (tangent stiffness -0.67)" in s.message and "nearest stable pose" in s.message
    # against simulation (strings held, the arm's own damping): pushed a little, the
    # stable balance stays, the unstable one falls away
    vi = MidpointVI(arm, 0.01)

    def deviation(q, d=0.01):
        q1 = q.copy()
        q1[:2] += [d, -d]
        tr = vi.simulate(q1, 300)
        return np.abs(tr.q[-1, :2] - q[:2]).max()

    assert deviation(s.q) < 1e-3                    # back within a tenth of the push after 3 s
    assert deviation(u.q) > 0.1                     # grown more than tenfold


def _balance(model, held):
    """Net string force and moment about the world origin, and gravity's, on the whole body."""
    F, M = np.zeros(3), np.zeros(3)
    for sg in string_geometry(model):
        a, b = world_points(model, held.q, [sg.hook, sg.origin])
        f = held.tensions[sg.name] * (b - a) / np.linalg.norm(b - a)
        F += f
        M += np.cross(a, f)
    G = model.kernels().frames(held.q)["G"]
    index = {f.name: i for i, f in enumerate(model.frames)}
    W, MW = np.zeros(3), np.zeros(3)
    for body in model.bodies:
        g = G[index[body.frame]]
        c = g[:, 3] + g[:, :3] @ np.asarray(body.com)
        w = body.mass * model.gravity
        W += w
        MW += np.cross(c, w)
    return F, M, W, MW


def test_marionette_rest_pose_is_held_and_balances_its_weight(puppet):
    # the wave skeleton's first pose through its map is the rest pose the map's comments
    # describe (a static equilibrium of the strings): it is held as it is
    desired = desired_trajectory(read_animation(MODELS / "wave_skeleton.bvh"),
                                 load_mapping(MODELS / "wave_skeleton_marionette3d.map.toml"), puppet, 0.01,
                                 duration=0.5)
    held, new = hold_start(puppet, desired, margin=0.1)
    assert held.exact and held.held and held.stable and held.residual < 1e-9
    assert min(held.tensions.values()) >= 0.1
    np.testing.assert_allclose(held.q[puppet.dynamic_indices], desired.q[0, puppet.dynamic_indices], atol=1e-8)
    # Newton's laws for the whole puppet: the strings carry its weight (1.51 kg) and its moment
    F, M, W, MW = _balance(puppet, held)
    assert W[2] == pytest.approx(-1.51 * 9.81, rel=1e-9)
    np.testing.assert_allclose(F, -W, atol=1e-8)
    np.testing.assert_allclose(M, -MW, atol=1e-8)
    # hold_start: free configurations take the held values, mapped ones stay
    free = ~desired.mapped
    np.testing.assert_allclose(new.q[:, free], np.tile(held.q[free], (desired.N + 1, 1)))
    np.testing.assert_array_equal(new.q[:, desired.mapped], desired.q[:, desired.mapped])
    assert np.all(new.dq[:, free] == 0)


def test_marionette_bent_knee_cannot_be_held_and_says_why(puppet):
    desired = desired_trajectory(read_animation(MODELS / "wave_skeleton.bvh"),
                                 load_mapping(MODELS / "wave_skeleton_marionette3d.map.toml"), puppet, 0.01,
                                 duration=0.5)
    q = desired.q[0].copy()
    q[puppet.config_index("l_knee")] += 0.3          # the shin no longer hangs vertical
    held = hold_pose(puppet, q, weights=desired.weights, margin=0.1)
    assert not held.exact
    knee = [u for u in held.unheld if u.config == "l_knee"]
    assert knee and knee[0].reason == "no string's hook moves with it, and gravity turns it"
    # its unbalanced torque is the shin's gravity torque about the knee (closed form)
    G = puppet.kernels().frames(q)["G"]
    index = {f.name: i for i, f in enumerate(puppet.frames)}
    shin = next(b for b in puppet.bodies if b.name == "l_shin")
    g = G[index[shin.frame]]
    lever = g[:, :3] @ np.asarray(shin.com)
    axis = g[:, :3] @ np.array([0.0, 1.0, 0.0])
    tau = np.cross(lever, shin.mass * puppet.gravity) @ axis
    assert abs(knee[0].residual) == pytest.approx(abs(tau), rel=1e-6)
    # the nearest held pose lets the shin hang again, and balances the weight
    assert held.held and held.stable
    g = puppet.kernels().frames(held.q)["G"][index[shin.frame]]
    tau_held = np.cross(g[:, :3] @ np.asarray(shin.com), shin.mass * puppet.gravity) @ (g[:, :3] @ [0.0, 1.0, 0.0])
    assert abs(tau_held) < 1e-9
    F, M, W, MW = _balance(puppet, held)
    np.testing.assert_allclose(F, -W, atol=1e-7)


def test_follow_moves_free_origins_with_their_hooks(puppet):
    desired = desired_trajectory(read_animation(MODELS / "wave_skeleton.bvh"),
                                 load_mapping(MODELS / "wave_skeleton_marionette3d.map.toml"), puppet, 0.01,
                                 duration=0.5)
    shifted = desired.q.copy()
    shifted[:, puppet.config_index("torso_y")] += np.linspace(0.0, 0.2, desired.N + 1)   # walk 0.2 m left
    from dataclasses import replace

    held, new = hold_start(puppet, replace(desired, q=shifted), margin=0.1, follow=True)
    for sg in string_geometry(puppet):
        y = new.q[:, puppet.config_index(f"{sg.name}_y")]
        hooks = np.array([world_points(puppet, qk, [sg.hook])[0] for qk in shifted])
        np.testing.assert_allclose(y - y[0], hooks[:, 1] - hooks[0, 1], atol=1e-9)
    assert new.q[-1, puppet.config_index("head_string_y")] - held.q[puppet.config_index("head_string_y")] > 0.19


def test_bad_input(arm):
    with pytest.raises(ValueError, match="q_desired must have shape"):
        hold_pose(arm, np.zeros(3))
    with pytest.raises(ValueError, match="margin must be"):
        hold_pose(arm, np.zeros(4), margin=-1.0)
    no_strings = load_model(MODELS / "pendulum.toml")
    with pytest.raises(ValueError, match="has no strings"):
        hold_pose(no_strings, np.zeros(no_strings.nq))


def test_walk_first_pose_leaves_the_saddle_for_a_stable_balance(puppet):
    """The real walk clip read from 0.0083 s (the README's command): the nearest
    balance is a saddle, and the stability-penalized solve from it lands on another
    saddle; hold_pose then leaves it down its unstable mode, both ways, and finds a
    stable one. Checked by simulation, as a puppeteer would: pushed by 1e-4 rad, the
    held pose stays within 1e-3 for 1.5 s, the saddle falls away by more than 0.1."""
    import vitraj
    from vitraj.dynamics.vi import project_configuration

    root = Path(__file__).resolve().parents[1]
    desired = vitraj.Desired.from_animation(root / "tests/data/bvh/walk.bvh",
                                            root / "models/walk_marionette3d.retarget.toml", puppet, dt=0.01,
                                            duration=0.5, start=0.0083)
    held, _ = hold_start(puppet, desired, margin=0.2)
    saddle = hold_pose(puppet, desired.q[0], weights=desired.weights, margin=0.2, stable_only=False)
    assert held.held and held.stable and min(held.tensions.values()) >= 0.2 - 1e-9
    assert not saddle.stable and saddle.stiffness < -0.1
    vi = MidpointVI(puppet, 0.01)
    D = puppet.dynamic_indices
    push = 1e-4 * np.random.default_rng(0).standard_normal(len(D))

    def deviation(q):
        q1 = q.copy()
        q1[D] += push
        tr = vi.simulate(project_configuration(puppet, q1), 150)
        return np.abs(tr.q[-1, D] - q[D]).max()

    assert deviation(held.q) < 1e-3
    assert deviation(saddle.q) > 0.1


def test_quasi_static_inputs_hold_the_desired_poses_at_their_knots(arm):
    """Every 0.2 s the path is the placement that holds the desired pose at rest (the
    closed-form torque balance of the arm: the origin where the hand force's line meets
    the bar, the length to the hand), from the given start at step 0."""
    from vitraj.dynamics.holding import quasi_static_inputs

    desired = desired_trajectory(read_animation(MODELS / "waving_arm.anim.toml"),
                                 load_mapping(MODELS / "waving_arm.map.toml"), arm, 0.01)
    start = np.array([0.5, 2.5])
    path = quasi_static_inputs(arm, desired, 0.01, start, spacing=0.2, margin=0.1)
    assert path.shape == (len(desired.q), 2)
    np.testing.assert_array_equal(path[0], start)
    checked = 0
    for k in range(20, len(desired.q), 20):
        F, origin = _string_holding_the_arm(*desired.q[k, :2])
        if F[1] <= 0.1:  # a pose only a pushing (or slack) string holds: not a closed-form hold
            continue
        assert path[k, 0] == pytest.approx(origin[0], abs=1e-7), k
        assert path[k, 1] == pytest.approx(np.linalg.norm(origin - _hand(desired.q[k, :2])), abs=1e-7), k
        checked += 1
    assert checked > 20
