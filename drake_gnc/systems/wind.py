"""The air the quadrotor flies in (the paper's future work, Sec. 5): mean wind plus Dryden
turbulence, and the drag it puts on the airframe (docs/wind.md).

- Turbulence: the Dryden model of MIL-F-8785C, low-altitude form [dryden]: gust components
  along the mean wind (u), across it (v) and vertical (w), each white noise through a
  shaping filter, discretised exactly (its samples are the continuous process's samples).
- Drag [drag]: linear rotor drag in the relative airspeed, per body axis (blade flapping and
  induced drag, the dominant term for a multirotor at low speed), plus quadratic parasitic
  drag of the frame: F = -R diag(c) R^T v_rel - c_p |v_rel| v_rel, v_rel = v - w.

`Aerodynamics` is the Drake wrapper: its state holds the filter, the wind and the force,
updated on the controller's clock; the force drives the plant's generalized-force input.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numba
import numpy as np
from scipy.linalg import cholesky, expm, solve_discrete_lyapunov

from drake_gnc.interrupts import deferred_sigint
from drake_gnc.math.rotations import rotate_to_body, rotate_to_map
from drake_gnc.math.vec3 import as_vec3
from drake_gnc.signals import PLANT_STATE
from drake_gnc.systems.sensors import SeededSystem, gaussian_noise

njit = functools.partial(numba.njit, cache=True)

FT = 0.3048  # m per foot: MIL-F-8785C's formulas are in feet
# The wind's noise is a stream of its own: the IMU's is gaussian_noise(seed, tick).
WIND_STREAM = 1 << 40


def dryden_intensities(gust_std_m_s, altitude_m):
    """(sigma_u, sigma_v, sigma_w) m/s and (L_u, L_v, L_w) m at `altitude_m` [dryden]:
    `gust_std` is the horizontal intensity sigma_u = sigma_v; sigma_w and the scales follow
    the low-altitude form (h in feet: L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2,
    sigma_w / sigma_u = (0.177 + 0.000823 h)^0.4), h clipped to [10, 1000] ft."""
    h = min(max(altitude_m / FT, 10.0), 1000.0)
    k = 0.177 + 0.000823 * h
    sigma = np.array([1.0, 1.0, k**0.4]) * gust_std_m_s
    length = np.array([h / k**1.2, h / k**1.2, h]) * FT
    return sigma, length


def dryden_state_space(sigma, length, airspeed_m_s):
    """Continuous shaping filters, one per axis, as one block-diagonal (A, B, C): white noise
    of unit intensity in (E[eta(t) eta(s)] = delta(t - s)), gusts u, v, w (m/s) out
    [dryden]. With T = L / V: H_u = sigma sqrt(2 L / V) / (1 + T s) and H_v, H_w =
    sigma sqrt(L / V) (1 + sqrt(3) T s) / (1 + T s)^2, whose output spectra are the
    standard's one-sided Phi(w) = |H(jw)|^2 / pi, each of variance sigma^2."""
    V = airspeed_m_s
    A = np.zeros((5, 5))
    B = np.zeros((5, 3))
    C = np.zeros((3, 5))
    T = length[0] / V
    A[0, 0] = -1.0 / T
    B[0, 0] = sigma[0] * math.sqrt(2.0 * length[0] / V) / T
    C[0, 0] = 1.0
    # v, w in controllable form: x1' = x2, x2' = -x1 / T^2 - 2 x2 / T + eta.
    for axis, (i, j) in ((1, (1, 2)), (2, (3, 4))):
        T = length[axis] / V
        g = sigma[axis] * math.sqrt(length[axis] / V)
        A[i, j] = 1.0
        A[j, i], A[j, j] = -1.0 / T**2, -2.0 / T
        B[j, axis] = 1.0
        C[axis, i], C[axis, j] = g / T**2, g * math.sqrt(3.0) / T
    return A, B, C


def discretise(A, B, dt):
    """Exact discretisation of x' = A x + B eta, eta white of unit density: x_{k+1} =
    Phi x_k + G n_k with n_k ~ N(0, I); G G^T = the integral of e^{A s} B B^T e^{A^T s} over
    one step (Van Loan's block exponential; G square, as many noise samples as states)."""
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = B @ B.T
    M[n:, n:] = A.T
    E = expm(M * dt)
    Phi = E[n:, n:].T
    Qd = Phi @ E[:n, n:]
    return Phi, cholesky(0.5 * (Qd + Qd.T) + 1e-18 * np.eye(n), lower=True)


@dataclass(frozen=True)
class DrydenModel:
    """The discretised gust filter: x_{k+1} = Phi x_k + G n_k, gust = M C x (map frame)."""

    Phi: np.ndarray
    G: np.ndarray
    C: np.ndarray
    M: np.ndarray  # columns: along the mean wind, across it, up (map frame)
    P0: np.ndarray  # Cholesky factor of the stationary covariance (the state at t = 0)

    @classmethod
    def build(cls, mean_m_s, gust_std_m_s, altitude_m, airspeed_m_s, dt):
        sigma, length = dryden_intensities(gust_std_m_s, altitude_m)
        A, B, C = dryden_state_space(sigma, length, airspeed_m_s)
        Phi, G = discretise(A, B, dt)
        P = solve_discrete_lyapunov(Phi, G @ G.T)
        P0 = cholesky(0.5 * (P + P.T) + 1e-18 * np.eye(len(P)), lower=True)
        heading = np.array([mean_m_s[0], mean_m_s[1], 0.0])
        along = (
            heading / np.linalg.norm(heading) if np.linalg.norm(heading) > 1e-9 else np.eye(3)[0]
        )
        M = np.column_stack([along, np.cross([0.0, 0.0, 1.0], along), [0.0, 0.0, 1.0]])
        return cls(*(np.ascontiguousarray(a) for a in (Phi, G, C, M, P0)))


@njit
def drag_force(q, velocity, wind, rotor_drag, parasitic_drag):
    """The air's force on the airframe, map frame, N [drag]: rotor drag -R diag(c) R^T v_rel
    plus parasitic drag -c_p |v_rel| v_rel, with v_rel = velocity - wind (m/s)."""
    rel = velocity - wind
    body = rotate_to_body(q, rel)
    rotor = rotate_to_map(q, as_vec3(rotor_drag) * body)
    return -rotor - parasitic_drag * np.linalg.norm(rel) * as_vec3(rel)


@njit
def aero_step(state, x, mean, Phi, G, C, M, rotor_drag, parasitic_drag, seed, tick):
    """One tick: the gust filter advanced with this tick's noise, the wind (map frame, m/s)
    and the drag at the plant's state."""
    x_next = Phi @ x + G @ gaussian_noise(seed + WIND_STREAM, tick, len(x))
    wind = mean + M @ (C @ x_next)
    q = state[PLANT_STATE.quaternion]
    q = q / np.linalg.norm(q)
    force = drag_force(q, state[PLANT_STATE.velocity], wind, rotor_drag, parasitic_drag)
    return x_next, wind, force


class Aerodynamics(SeededSystem):
    """Wind (mean + Dryden gusts) and the drag it puts on the airframe, sampled on the
    controller's clock and held (ZOH), as the rotor commands are.

    Input `plant_state` (signals.PLANT_STATE). Parameter: the seed (`set_seed`). Outputs:
    `wind_velocity` (3, m/s, map frame) and `generalized_force` (6: zero torque, then the
    drag force in N, map frame, at the body's centre of mass: the plant's
    applied-generalized-force layout for a free body)."""

    def __init__(self, wind, vehicle, altitude_m, airspeed_m_s, period_s):
        super().__init__()
        self.set_name("aerodynamics")
        self.period_s = period_s
        self._mean = np.array(wind.mean_m_s, float)
        self._model = DrydenModel.build(
            self._mean, wind.gust_std_m_s, altitude_m, airspeed_m_s, period_s
        )
        self._rotor_drag = np.array(vehicle.rotor_drag_n_s_m, float)
        self._parasitic = float(vehicle.parasitic_drag_n_s2_m2)
        self._state = self.DeclareVectorInputPort("plant_state", PLANT_STATE.size)
        self._filter = self.DeclareDiscreteState(5)
        self._wind = self.DeclareDiscreteState(self._mean)
        self._force = self.DeclareDiscreteState(6)
        self.DeclareInitializationDiscreteUpdateEvent(self._start)
        self.DeclarePeriodicDiscreteUpdateEvent(period_s, 0.0, self._tick)
        self.DeclareStateOutputPort("wind_velocity", self._wind)
        self.DeclareStateOutputPort("generalized_force", self._force)
        with deferred_sigint():  # compiled now, not inside the first timed tick
            level = np.eye(1, PLANT_STATE.size)[0]
            self._advance(level, np.zeros(5), 0, 0)
            drag_force(level[:4], np.zeros(3), np.zeros(3), self._rotor_drag, self._parasitic)

    def air(self, root_context):
        """[wind_velocity (3), generalized_force (6)] held now in this simulation."""
        mine = self.GetMyContextFromRoot(root_context)
        return np.concatenate(
            [
                mine.get_discrete_state(self._wind).get_value(),
                mine.get_discrete_state(self._force).get_value(),
            ]
        )

    def _advance(self, state, x, seed, tick):
        m = self._model
        return aero_step(
            state,
            x,
            self._mean,
            m.Phi,
            m.G,
            m.C,
            m.M,
            self._rotor_drag,
            self._parasitic,
            seed,
            tick,
        )

    def _write(self, discrete_state, x, wind, force):
        discrete_state.get_mutable_vector(self._filter).SetFromVector(x)
        discrete_state.get_mutable_vector(self._wind).SetFromVector(wind)
        f = np.zeros(6)
        f[3:] = force
        discrete_state.get_mutable_vector(self._force).SetFromVector(f)

    def _start(self, context, discrete_state):
        # The gusts start stationary: the filter's state drawn from its steady covariance.
        seed = self.seed(context)
        x0 = self._model.P0 @ gaussian_noise(seed + WIND_STREAM, 1 << 50, 5)
        wind = self._mean + self._model.M @ (self._model.C @ x0)
        q = self._state.Eval(context)
        force = drag_force(
            q[PLANT_STATE.quaternion] / np.linalg.norm(q[PLANT_STATE.quaternion]),
            q[PLANT_STATE.velocity],
            wind,
            self._rotor_drag,
            self._parasitic,
        )
        self._write(discrete_state, x0, wind, force)

    def _tick(self, context, discrete_state):
        # On entry `discrete_state` holds the current values: a writeable view, the kind the
        # compiled step was warmed up with (a read-only one would compile it again in flight).
        x = discrete_state.get_mutable_value(self._filter)
        tick = round(context.get_time() / self.period_s)
        self._write(
            discrete_state,
            *self._advance(self._state.Eval(context), x, self.seed(context), tick),
        )
