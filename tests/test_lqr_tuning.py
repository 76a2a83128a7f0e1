"""Offline gain design against closed forms and the tables of docs/model.md §§5.1-5.3."""

import json
import math

import control
import numpy as np
import pytest

from controllers import lqr_tuning as lt
from viscobal_env.config import SimConfig

# docs/model.md §5.1: w_u -> (K_p, K_d, K_a, K_j) of the 4th-order integrator LQR.
FLEX_K_TABLE = {
    1e-6: (1000.0, 464.687, 107.967, 14.6947),
    1e-7: (3162.28, 1101.95, 191.995, 19.5957),
    1e-8: (10000.0, 2613.13, 341.421, 26.1313),
    1e-9: (31622.8, 6196.70, 607.143, 34.8466),
    1e-10: (1e5, 14694.7, 1079.67, 46.4687),
    1e-11: (316228.0, 34846.9, 1919.98, 61.9678),
    1e-12: (1e6, 82634.3, 3414.21, 82.6343),
}
# docs/model.md §5.1: TSID-Rigid (K_p, K_d), in the order of TSID_RIGID_WU.
RIGID_TABLE = [
    (5.62341, 3.35363),
    (8.25404, 4.06301),
    (12.1153, 4.92245),
    (17.7828, 5.96369),
    (26.1016, 7.22517),
    (38.3119, 8.75350),
    (56.2341, 10.6051),
]
# docs/model.md §5.2: w_u -> (K_p^adm, K_d^adm, K_p^m, K_d^m).
ADM_TABLE = {
    1e-6: (1.06898, 14.6947, 9.35472, 4.34701),
    1e-7: (1.90094, 19.5957, 16.6353, 5.79684),
    1e-8: (3.38041, 26.1313, 29.5822, 7.73021),
    1e-9: (6.01131, 34.8466, 52.6054, 10.3084),
    1e-10: (10.6898, 46.4687, 93.5472, 13.7465),
    1e-11: (19.0097, 61.9678, 166.352, 18.3312),
    1e-12: (33.8041, 82.6343, 295.822, 24.4451),
}
# docs/model.md §5.3: w_u -> (state cost [m], snap cost [m/s^4], peak jerk [m/s^3]).
COST_TABLE = {
    1e-6: (6.08e-3, 4.73, 2.31),
    1e-7: (3.95e-3, 9.72, 4.11),
    1e-8: (2.56e-3, 20.0, 7.31),
    1e-9: (1.67e-3, 41.2, 13.0),
    1e-10: (1.08e-3, 84.8, 23.1),
    1e-11: (7.02e-4, 175.0, 41.1),
    1e-12: (4.56e-4, 361.0, 73.1),
}
# Agreement to 4 significant digits: within half a unit of the 4th digit, relative.
RTOL_4_DIGITS = 5e-4


def test_sweeps_are_the_published_grids():
    np.testing.assert_allclose(lt.FLEX_K_WU, [10.0**-e for e in range(6, 13)], rtol=1e-12)
    np.testing.assert_allclose(lt.TSID_RIGID_WU, 10.0 ** np.linspace(-1.5, -3.5, 7), rtol=1e-12)
    assert list(FLEX_K_TABLE) == pytest.approx(list(lt.FLEX_K_WU), rel=1e-12)


def test_nominal_stiffness_matches_the_simulator():
    assert lt.NOMINAL_STIFFNESS == SimConfig().nominal_stiffness


def test_integrator_chain_shapes():
    a, b = lt.integrator_chain(4)
    np.testing.assert_array_equal(a, np.diag([1.0, 1.0, 1.0], k=1))
    np.testing.assert_array_equal(b.ravel(), [0.0, 0.0, 0.0, 1.0])


@pytest.mark.parametrize(("q", "r"), [(1.0, 1.0), (1.0, 1e-6), (4.0, 0.25), (2.5, 3e-3)])
def test_scalar_integrator_closed_form(q, r):
    # x' = u, J = int q x^2 + r u^2: the CARE 2 s - s^2 / r + q = 0 gives K = s / r = sqrt(q / r).
    k = lt.lqr_gains(1, w_u=r, state_weights=[q])
    assert k.shape == (1,)
    assert k[0] == pytest.approx(math.sqrt(q / r), rel=1e-10)


@pytest.mark.parametrize("w_u", lt.FLEX_K_WU)
def test_flex_k_gains_match_table(w_u):
    gains = lt.design_flex_k(w_u)
    np.testing.assert_allclose(gains.to_array(), FLEX_K_TABLE[w_u], rtol=RTOL_4_DIGITS)
    assert gains.design["method"] == "lqr"
    assert gains.design["w_u"] == w_u
    assert gains.design["Q"] == np.diag([1.0, 0.0, 0.0, 0.0]).tolist()


@pytest.mark.parametrize("w_u", lt.FLEX_K_WU)
def test_flex_k_gains_match_python_control_directly(w_u):
    a, b = lt.integrator_chain(4)
    k, _, _ = control.lqr(a, b, np.diag([1.0, 0.0, 0.0, 0.0]), w_u)
    np.testing.assert_allclose(lt.lqr_gains(4, w_u=w_u), np.asarray(k).ravel(), rtol=1e-12)


@pytest.mark.parametrize(("w_u", "expected"), list(zip(lt.TSID_RIGID_WU, RIGID_TABLE, strict=True)))
def test_tsid_rigid_gains_match_table(w_u, expected):
    gains = lt.design_tsid_rigid(w_u)
    np.testing.assert_allclose([gains.kp, gains.kd], expected, rtol=RTOL_4_DIGITS)
    # Double-integrator closed form: K_p = w_u^-1/2, K_d = sqrt(2 K_p).
    assert gains.kp == pytest.approx(w_u**-0.5, rel=1e-8)
    assert gains.kd == pytest.approx(math.sqrt(2.0 * gains.kp), rel=1e-8)


@pytest.mark.parametrize("w_u", lt.FLEX_K_WU)
def test_tsid_adm_mapping_matches_table(w_u):
    gains = lt.design_tsid_adm(w_u, stiffness=lt.NOMINAL_STIFFNESS)
    actual = [gains.kp_adm, gains.kd_adm, gains.kp_mom, gains.kd_mom]
    np.testing.assert_allclose(actual, ADM_TABLE[w_u], rtol=RTOL_4_DIGITS)


@pytest.mark.parametrize("w_u", lt.FLEX_K_WU)
def test_tsid_adm_mapping_reproduces_the_4th_order_gain(w_u):
    # c'''' = -c K_p^adm (K_p^m e + K_d^m e') - (1 + c) K_p^adm e'' - K_d^adm e''' must equal -K x.
    g = lt.design_tsid_adm(w_u, stiffness=lt.NOMINAL_STIFFNESS, c=100.0)
    c = 100.0
    recovered = [c * g.kp_adm * g.kp_mom, c * g.kp_adm * g.kd_mom, (1 + c) * g.kp_adm, g.kd_adm]
    np.testing.assert_allclose(recovered, lt.design_flex_k(w_u).to_array(), rtol=1e-12)


@pytest.mark.parametrize(("alpha", "kf"), [(0.01, 0.05), (0.1, 0.005), (1.0, 5e-4)])
def test_tsid_adm_force_gain_is_c_over_stiffness(alpha, kf):
    gains = lt.design_tsid_adm(1e-8, stiffness=alpha * lt.NOMINAL_STIFFNESS)
    assert gains.kf == pytest.approx(kf, rel=1e-12)
    assert gains.design["stiffness"] == alpha * lt.NOMINAL_STIFFNESS
    assert gains.design["c"] == 100.0


def test_adm_ctrl_is_the_hand_tuned_set():
    gains = lt.design_adm_ctrl()
    np.testing.assert_array_equal(gains.to_array(), [30.6694018561, 10.2970910213, 1e4, 200.0, 8e-3, 8e-3])
    assert gains.design["method"] == "hand-tuned"
    assert gains.design["w_u"] is None


@pytest.mark.parametrize("w_u", lt.FLEX_K_WU)
def test_flex_k_poles_are_butterworth(w_u):
    poles = lt.closed_loop_poles(4, lt.design_flex_k(w_u).to_array())
    assert np.all(poles.real < 0)
    np.testing.assert_allclose(np.abs(poles), w_u ** (-1 / 8), rtol=1e-4)
    # 4th-order Butterworth: angles pi/2 + (2j + 1) pi / 8, j = 0..3.
    expected = np.sort(np.pi / 2 + (2 * np.arange(4) + 1) * np.pi / 8)
    np.testing.assert_allclose(np.sort(np.mod(np.angle(poles), 2 * np.pi)), expected, atol=1e-4)


@pytest.mark.parametrize("w_u", lt.TSID_RIGID_WU)
def test_tsid_rigid_poles_are_butterworth(w_u):
    poles = lt.closed_loop_poles(2, lt.design_tsid_rigid(w_u).to_array())
    assert np.all(poles.real < 0)
    np.testing.assert_allclose(np.abs(poles), w_u ** (-1 / 4), rtol=1e-8)
    np.testing.assert_allclose(np.sort(np.mod(np.angle(poles), 2 * np.pi)), [3 * np.pi / 4, 5 * np.pi / 4])


def test_every_tuned_gain_set_is_stable():
    for w_u in lt.FLEX_K_WU:
        adm = lt.design_tsid_adm(w_u, stiffness=2e3)
        c = adm.design["c"]
        k = [c * adm.kp_adm * adm.kp_mom, c * adm.kp_adm * adm.kd_mom, (1 + c) * adm.kp_adm, adm.kd_adm]
        assert np.all(lt.closed_loop_poles(4, k).real < 0)


@pytest.mark.parametrize("w_u", lt.FLEX_K_WU)
def test_expected_costs_match_table(w_u):
    # The table prints 3 significant digits; require agreement to those (the brief asks 2).
    costs = lt.expected_costs(lt.design_flex_k(w_u).to_array())
    state, snap, jerk = COST_TABLE[w_u]
    assert costs["state_cost"] == pytest.approx(state, rel=5e-3)
    assert costs["snap_cost"] == pytest.approx(snap, rel=5e-3)
    assert costs["peak_jerk"] == pytest.approx(jerk, rel=5e-3)


@pytest.mark.parametrize("w_u", [1e-6, 1e-9, 1e-12])
def test_expected_state_cost_matches_the_continuous_integral(w_u):
    # int_0^inf e^2 dt = x0' W x0 with (A - BK)' W + W (A - BK) + Q = 0; the 1 ms rectangle rule
    # and the 6 s horizon cost far less than 1 %.
    k = lt.design_flex_k(w_u).to_array()
    a, b = lt.integrator_chain(4)
    x0 = np.array([0.0, 0.1, 0.0, 0.0])
    w = control.lyap((a - b @ k[None, :]).T, np.diag([1.0, 0.0, 0.0, 0.0]))
    costs = lt.expected_costs(k, x0=x0, dt=1e-3, n=6000)
    assert costs["state_cost"] == pytest.approx(math.sqrt(x0 @ w @ x0 / 6.0), rel=1e-3)


def test_expected_costs_rigid_matches_the_continuous_integral():
    k = lt.design_tsid_rigid(lt.TSID_RIGID_WU[3]).to_array()
    a, b = lt.integrator_chain(2)
    x0 = np.array([0.0, 0.1])
    acl = a - b @ k[None, :]
    w_state = control.lyap(acl.T, np.diag([1.0, 0.0]))
    w_input = control.lyap(acl.T, np.outer(k, k))
    costs = lt.expected_costs_rigid(k)
    assert costs["state_cost"] == pytest.approx(math.sqrt(x0 @ w_state @ x0 / 6.0), rel=1e-3)
    assert costs["acc_cost"] == pytest.approx(math.sqrt(x0 @ w_input @ x0 / 6.0), rel=1e-2)
    assert costs["peak_acc"] == pytest.approx(k[1] * 0.1, rel=1e-12)  # |u| peaks at t = 0


def test_to_array_from_array_round_trip():
    for gains in (lt.design_flex_k(1e-8), lt.design_tsid_rigid(1e-2), lt.design_tsid_adm(1e-8, stiffness=2e4)):
        assert type(gains).from_array(gains.to_array(), design=gains.design) == gains
    assert lt.AdmCtrlGains.from_array(lt.design_adm_ctrl().to_array()) == lt.design_adm_ctrl()


def test_tune_all_counts_and_order():
    table = lt.tune_all()
    assert {name: len(sets) for name, sets in table.items()} == {
        "tsid_rigid": 21,
        "adm_ctrl": 3,
        "tsid_adm": 21,
        "tsid_flex_k": 21,
    }
    assert [s.alpha for s in table["tsid_adm"][::7]] == [0.01, 0.1, 1.0]
    assert [s.w_u for s in table["tsid_flex_k"][:7]] == pytest.approx(list(lt.FLEX_K_WU))
    assert [s.gains.kf for s in table["tsid_adm"][::7]] == pytest.approx([0.05, 0.005, 5e-4])
    assert table["adm_ctrl"][0].w_u is None


def test_gain_file_json_round_trip(tmp_path):
    path = lt.write_gain_file(tmp_path / "gains" / "gains.json")
    doc = json.loads(path.read_text())
    assert doc["format_version"] == 1
    assert "lqr_tuning" in doc["generator"]
    assert set(lt.CONTROLLER_GAINS) <= set(doc)
    assert lt.load_gain_file(path) == lt.tune_all()


def test_gain_file_rejects_other_versions(tmp_path):
    path = lt.write_gain_file(tmp_path / "gains.json")
    doc = json.loads(path.read_text())
    doc["format_version"] = 2
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="format_version must be 1, got 2"):
        lt.load_gain_file(path)


def test_gain_file_rejects_unknown_gain_names(tmp_path):
    path = lt.write_gain_file(tmp_path / "gains.json", stiffness_multipliers=(1.0,))
    doc = json.loads(path.read_text())
    doc["tsid_rigid"][0]["gains"]["kx"] = doc["tsid_rigid"][0]["gains"].pop("kp")
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"tsid_rigid gains must be named \['kp', 'kd'\]"):
        lt.load_gain_file(path)


def test_format_tables_lists_every_table():
    text = lt.format_tables()
    for title in ("TSID-Flex-K", "TSID-Rigid", "TSID-Adm", "Adm-Ctrl", "Expected costs"):
        assert title in text
    assert "2613.13" in text  # K_d at w_u = 1e-8
    assert "0.05 (alpha = 0.01)" in text


@pytest.mark.parametrize("bad", [0.0, -1e-8, math.nan, math.inf, -math.inf])
def test_bad_w_u_raises(bad):
    with pytest.raises(ValueError, match=r"w_u must be a finite number > 0 \[s\^8\], got"):
        lt.design_flex_k(bad)
    with pytest.raises(ValueError, match=r"w_u must be a finite number > 0 \[s\^4\], got"):
        lt.design_tsid_rigid(bad)
    with pytest.raises(ValueError, match="w_u"):
        lt.design_tsid_adm(bad, stiffness=2e5)


@pytest.mark.parametrize("bad", [0.0, -2e5, math.nan, math.inf])
def test_bad_stiffness_raises(bad):
    with pytest.raises(ValueError, match=r"stiffness must be a finite number > 0 \[N/m\]"):
        lt.design_tsid_adm(1e-8, stiffness=bad)


def test_bad_arguments_name_the_parameter():
    with pytest.raises(ValueError, match=r"c must be a finite number > 0"):
        lt.design_tsid_adm(1e-8, stiffness=2e5, c=0.0)
    with pytest.raises(ValueError, match=r"order must be an integer >= 1 \[-\], got 0"):
        lt.lqr_gains(0, w_u=1.0)
    with pytest.raises(ValueError, match="state_weights must have shape"):
        lt.lqr_gains(2, w_u=1.0, state_weights=[1.0])
    with pytest.raises(ValueError, match=r"state_weights\[1\] must be a finite number >= 0"):
        lt.lqr_gains(2, w_u=1.0, state_weights=[1.0, -1.0])
    with pytest.raises(ValueError, match="state_weights must be finite"):
        lt.lqr_gains(2, w_u=1.0, state_weights=[1.0, math.nan])
    with pytest.raises(ValueError, match="gains must have shape"):
        lt.closed_loop_poles(4, [1.0, 2.0])
    with pytest.raises(ValueError, match="gains must be finite"):
        lt.expected_costs([1.0, 2.0, math.inf, 4.0])
    with pytest.raises(ValueError, match=r"dt must be a finite number > 0 \[s\]"):
        lt.expected_costs([1.0, 2.0, 3.0, 4.0], dt=0.0)
    with pytest.raises(ValueError, match=r"n must be an integer >= 2"):
        lt.expected_costs([1.0, 2.0, 3.0, 4.0], n=1)
    with pytest.raises(ValueError, match=r"stiffness multiplier alpha must be a finite number > 0"):
        lt.tune_all(stiffness_multipliers=(0.0,))


def test_gain_records_reject_non_positive_gains():
    with pytest.raises(ValueError, match=r"kd must be a finite number > 0 \[1/s\], got -1.0"):
        lt.TsidRigidGains(kp=1.0, kd=-1.0)
    with pytest.raises(ValueError, match=r"kf must be a finite number > 0 \[m/N\], got nan"):
        lt.TsidAdmGains(kp_adm=1.0, kd_adm=1.0, kp_mom=1.0, kd_mom=1.0, kf=math.nan)
    with pytest.raises(ValueError, match=r"TsidFlexKGains gains .* must have shape \(4,\)"):
        lt.TsidFlexKGains.from_array([1.0, 2.0, 3.0])
