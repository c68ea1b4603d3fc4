"""The 6-DOF BlueROV2 model of the paper, eqs. (1)-(13), written once in CasADi.

State ``x = [eta, nu]`` with ``eta = [x, y, z, phi, theta, psi]`` (earth frame NED, ZYX Euler
angles) and ``nu = [u, v, w, p, q, r]`` (body frame FRD). Kinetics (eq. 6, Fossen 2021 ch. 10
for the current)::

    M nu_dot + C_RB(nu) nu + C_A(nu_r) nu_r + D(nu_r) nu_r + g(eta) = tau,
    nu_r = nu - [R_zyx(Theta)^T v_c; 0]

with ``v_c`` the water velocity in the earth frame. The same expressions serve the NMPC
(symbolically), the truth plant and the L1 predictor (numerically, by calling the CasADi
Functions below): there is no second copy of the dynamics in the project.

Public entry points: :func:`load_vehicle`, :func:`dynamics`, :func:`rk4`, :func:`inverse_dynamics`.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from companion.config import Section, read_yaml

__all__ = [
    "Vehicle", "load_vehicle", "parse_vehicle", "Rzyx", "Tzyx", "Smtrx", "Jeta",
    "mass_matrix", "coriolis_rb", "coriolis_added", "damping_matrix", "gvect",
    "dynamics", "rk4", "inverse_dynamics", "NX", "NU",
]

NX = 12  #: state size [eta, nu]
NU = 6   #: wrench size [X, Y, Z, K, M, N]

# Magnitude ranges the loader accepts (generous for any small ROV; negative for hydro derivatives).
_MASS_RANGE = (0.1, 1000.0)
_INERTIA_RANGE = (1e-4, 100.0)
_HYDRO_RANGE = (-1000.0, 0.0)


@dataclass(frozen=True)
class Vehicle:
    """Validated rigid-body, hydrodynamic and restoring parameters (Table 3, eqs. 7-10).

    Hydrodynamic derivatives keep Fossen's sign convention (all <= 0).
    """

    name: str
    m: float
    Ix: float
    Iy: float
    Iz: float
    added_mass: tuple[float, ...]          # Xud, Yvd, Zwd, Kpd, Mqd, Nrd
    linear_damping: tuple[float, ...]      # Xu, Yv, Zw, Kp, Mq, Nr
    quadratic_damping: tuple[float, ...]   # Xuu, Yvv, Zww, Kpp, Mqq, Nrr
    g: float
    buoyancy_ratio: float
    r_b: tuple[float, float, float]
    source: str = ""
    extra: dict[str, Any] = dataclasses.field(default_factory=dict, compare=False, repr=False)

    @property
    def W(self) -> float:
        """Weight W = m g (eq. 10)."""
        return self.m * self.g

    @property
    def B(self) -> float:
        """Buoyancy B = buoyancy_ratio * W (eq. 10 assumes B = W)."""
        return self.buoyancy_ratio * self.W

    @property
    def M_RB(self) -> np.ndarray:
        return np.diag([self.m, self.m, self.m, self.Ix, self.Iy, self.Iz])

    @property
    def M_A(self) -> np.ndarray:
        return -np.diag(self.added_mass)

    def scaled(self, factor: float) -> "Vehicle":
        """The same vehicle with mass, inertia, added mass and damping multiplied by ``factor``.

        Used for the paper's model-uncertainty condition (the controller's model at 80 %).
        """
        s = float(factor)
        return dataclasses.replace(
            self,
            name=f"{self.name}@{s:g}",
            m=self.m * s, Ix=self.Ix * s, Iy=self.Iy * s, Iz=self.Iz * s,
            added_mass=tuple(a * s for a in self.added_mass),
            linear_damping=tuple(a * s for a in self.linear_damping),
            quadratic_damping=tuple(a * s for a in self.quadratic_damping),
        )


def parse_vehicle(root: Section) -> Vehicle:
    """Build a :class:`Vehicle` from the root section of a vehicle YAML, validating every field."""
    root.only(["name", "rigid_body", "added_mass", "linear_damping", "quadratic_damping",
               "restoring", "thrusters", "battery"])
    rb = root.section("rigid_body")
    rb.only(["m", "Ix", "Iy", "Iz"])
    m = rb.number("m", *_MASS_RANGE)
    inertia = [rb.number(k, *_INERTIA_RANGE) for k in ("Ix", "Iy", "Iz")]

    def hydro(sec_name: str, keys: list[str]) -> tuple[float, ...]:
        sec = root.section(sec_name)
        sec.only(keys)
        return tuple(sec.number(k, *_HYDRO_RANGE) for k in keys)

    added = hydro("added_mass", ["Xud", "Yvd", "Zwd", "Kpd", "Mqd", "Nrd"])
    lin = hydro("linear_damping", ["Xu", "Yv", "Zw", "Kp", "Mq", "Nr"])
    quad = hydro("quadratic_damping", ["Xuu", "Yvv", "Zww", "Kpp", "Mqq", "Nrr"])
    rest = root.section("restoring")
    rest.only(["g", "buoyancy_ratio", "r_b"])
    g = rest.number("g", 9.7, 9.9)
    ratio = rest.number("buoyancy_ratio", 0.8, 1.2)
    r_b = rest.vector("r_b", 3, -0.5, 0.5)
    extra = {k: root.data[k] for k in ("thrusters", "battery") if k in root.data}
    return Vehicle(
        name=root.string("name", "vehicle"), m=m, Ix=inertia[0], Iy=inertia[1], Iz=inertia[2],
        added_mass=added, linear_damping=lin, quadratic_damping=quad,
        g=g, buoyancy_ratio=ratio, r_b=(r_b[0], r_b[1], r_b[2]), source=root.file, extra=extra,
    )


def load_vehicle(path: str | os.PathLike[str] = "vehicle/bluerov2_heavy.yaml") -> Vehicle:
    """Read and validate a vehicle YAML (default: the shipped BlueROV2 Heavy).

    Raises :class:`~companion.config.ConfigError` with one line naming file, field and range.
    """
    return parse_vehicle(read_yaml(path))


# ---------------------------------------------------------------------------------------------
# Kinematics, eqs. (1)-(5)
# ---------------------------------------------------------------------------------------------
def _matrix(rows: list[list[Any]]) -> Any:
    """Rows of entries as a numpy array when every entry is a number (fast numeric use, e.g.
    the companion's telemetry), else as a CasADi matrix (symbolic use in the dynamics)."""
    if all(isinstance(e, (int, float, np.floating, np.integer)) for r in rows for e in r):
        return np.array(rows, dtype=float)
    return ca.vertcat(*[ca.horzcat(*r) for r in rows])


def Smtrx(a: Any) -> Any:
    """Skew-symmetric cross-product matrix: S(a) b = a x b."""
    return _matrix([
        [0, -a[2], a[1]],
        [a[2], 0, -a[0]],
        [-a[1], a[0], 0],
    ])


def Rzyx(phi: Any, theta: Any, psi: Any) -> Any:
    """Body-to-earth rotation R_1 = R_z(psi) R_y(theta) R_x(phi), eq. (4)."""
    cphi, sphi = ca.cos(phi), ca.sin(phi)
    cth, sth = ca.cos(theta), ca.sin(theta)
    cpsi, spsi = ca.cos(psi), ca.sin(psi)
    return _matrix([
        [cpsi * cth, -spsi * cphi + cpsi * sth * sphi, spsi * sphi + cpsi * cphi * sth],
        [spsi * cth, cpsi * cphi + sphi * sth * spsi, -cpsi * sphi + sth * spsi * cphi],
        [-sth, cth * sphi, cth * cphi],
    ])


def Tzyx(phi: Any, theta: Any) -> Any:
    """Euler-rate transform R_2: Theta_dot = T(Theta) omega, eq. (5) (singular at theta = +-90 deg)."""
    cphi, sphi = ca.cos(phi), ca.sin(phi)
    cth, tth = ca.cos(theta), ca.tan(theta)
    return _matrix([
        [1, sphi * tth, cphi * tth],
        [0, cphi, -sphi],
        [0, sphi / cth, cphi / cth],
    ])


def Jeta(eta: Any) -> Any:
    """J(eta) = blkdiag(R_zyx, T_zyx), eq. (1): eta_dot = J(eta) nu."""
    R = Rzyx(eta[3], eta[4], eta[5])
    T = Tzyx(eta[3], eta[4])
    Z = ca.DM.zeros(3, 3)
    return ca.vertcat(ca.horzcat(R, Z), ca.horzcat(Z, T))


# ---------------------------------------------------------------------------------------------
# Kinetics, eqs. (6)-(10)
# ---------------------------------------------------------------------------------------------
def mass_matrix(v: Vehicle) -> np.ndarray:
    """M = M_RB + M_A = diag(m - Xud, m - Yvd, m - Zwd, Ix - Kpd, Iy - Mqd, Iz - Nrd), eq. (7)."""
    return v.M_RB + v.M_A


def coriolis_rb(v: Vehicle, nu: Any) -> Any:
    """Rigid-body Coriolis matrix with the CG at the origin (Fossen 2021, eq. 3.64).

    C_RB(nu) = [[0, -m S(nu1)], [-m S(nu1), -S(I_b nu2)]]; skew-symmetric.
    """
    nu1, nu2 = nu[0:3], nu[3:6]
    Ib_nu2 = ca.vertcat(v.Ix * nu2[0], v.Iy * nu2[1], v.Iz * nu2[2])
    Z = ca.DM.zeros(3, 3)
    return ca.vertcat(
        ca.horzcat(Z, -v.m * Smtrx(nu1)),
        ca.horzcat(-v.m * Smtrx(nu1), -Smtrx(Ib_nu2)),
    )


def coriolis_added(v: Vehicle, nu_r: Any) -> Any:
    """Added-mass Coriolis matrix for a diagonal M_A (Fossen 2021, eq. 6.43).

    C_A(nu_r) = [[0, -S(A11 nu_r1)], [-S(A11 nu_r1), -S(A22 nu_r2)]], A = M_A; skew-symmetric.
    """
    a = [-c for c in v.added_mass]
    a1 = ca.vertcat(a[0] * nu_r[0], a[1] * nu_r[1], a[2] * nu_r[2])
    a2 = ca.vertcat(a[3] * nu_r[3], a[4] * nu_r[4], a[5] * nu_r[5])
    Z = ca.DM.zeros(3, 3)
    return ca.vertcat(ca.horzcat(Z, -Smtrx(a1)), ca.horzcat(-Smtrx(a1), -Smtrx(a2)))


def damping_matrix(v: Vehicle, nu_r: Any) -> Any:
    """D(nu_r) = diag(-Xu - Xuu|u_r|, ..., -Nr - Nrr|r|), eq. (9); positive definite."""
    diag = [-v.linear_damping[i] - v.quadratic_damping[i] * ca.fabs(nu_r[i]) for i in range(6)]
    return ca.diag(ca.vertcat(*diag))


def gvect(v: Vehicle, eta: Any) -> Any:
    """Restoring forces g(eta), eq. (10), CG at the origin, CB at r_b (Fossen 2021, eq. 4.6)."""
    W, B = v.W, v.B
    xb, yb, zb = v.r_b
    phi, theta = eta[3], eta[4]
    sth, cth = ca.sin(theta), ca.cos(theta)
    sphi, cphi = ca.sin(phi), ca.cos(phi)
    return ca.vertcat(
        (W - B) * sth,
        -(W - B) * cth * sphi,
        -(W - B) * cth * cphi,
        yb * B * cth * cphi - zb * B * cth * sphi,
        -zb * B * sth - xb * B * cth * cphi,
        xb * B * cth * sphi + yb * B * sth,
    )


def _relative_velocity(eta: Any, nu: Any, v_c: Any) -> Any:
    """nu_r = nu - [R_zyx^T v_c; 0]: the current seen in the body frame (Fossen 2021, ch. 10)."""
    R = Rzyx(eta[3], eta[4], eta[5])
    return nu - ca.vertcat(R.T @ v_c, ca.DM.zeros(3, 1))


def _bias(v: Vehicle, x: Any, v_c: Any) -> Any:
    """n(x, v_c) = C_RB(nu) nu + C_A(nu_r) nu_r + D(nu_r) nu_r + g(eta), so M nu_dot = tau - n."""
    eta, nu = x[0:6], x[6:12]
    nu_r = _relative_velocity(eta, nu, v_c)
    return (coriolis_rb(v, nu) @ nu + coriolis_added(v, nu_r) @ nu_r
            + damping_matrix(v, nu_r) @ nu_r + gvect(v, eta))


def _symbols() -> tuple[ca.SX, ca.SX, ca.SX]:
    return ca.SX.sym("x", NX), ca.SX.sym("tau", NU), ca.SX.sym("v_c", 3)


def dynamics(vehicle: Vehicle) -> ca.Function:
    """x_dot = f(x, tau, v_c), eq. (13) with the current of section 3.1.

    ``x`` (12): [x y z phi theta psi u v w p q r]; ``tau`` (6): body wrench in N and N m;
    ``v_c`` (3): water velocity in the earth frame, m/s.
    """
    x, tau, v_c = _symbols()
    Minv = np.linalg.inv(mass_matrix(vehicle))
    eta_dot = Jeta(x[0:6]) @ x[6:12]
    nu_dot = ca.DM(Minv) @ (tau - _bias(vehicle, x, v_c))
    return ca.Function("f", [x, tau, v_c], [ca.vertcat(eta_dot, nu_dot)],
                       ["x", "tau", "v_c"], ["x_dot"])


def inverse_dynamics(vehicle: Vehicle) -> ca.Function:
    """tau = M nu_dot + n(x, v_c): the wrench that produces ``nu_dot`` in state ``x`` (eq. 6)."""
    x, _, v_c = _symbols()
    nu_dot = ca.SX.sym("nu_dot", NU)
    tau = ca.DM(mass_matrix(vehicle)) @ nu_dot + _bias(vehicle, x, v_c)
    return ca.Function("tau_id", [x, nu_dot, v_c], [tau], ["x", "nu_dot", "v_c"], ["tau"])


def rk4(f: ca.Function | Vehicle, dt: float) -> ca.Function:
    """Classical RK4 step X(k+1) = f_RK4(X(k), tau(k), dt), eq. (12), tau and v_c held over dt.

    ``f`` is a continuous dynamics Function (x, tau, v_c) -> x_dot or a :class:`Vehicle`.
    """
    if isinstance(f, Vehicle):
        f = dynamics(f)
    if not dt > 0:
        raise ValueError(f"rk4: dt must be > 0, got {dt}")
    x, tau, v_c = _symbols()
    k1 = f(x, tau, v_c)
    k2 = f(x + dt / 2 * k1, tau, v_c)
    k3 = f(x + dt / 2 * k2, tau, v_c)
    k4 = f(x + dt * k3, tau, v_c)
    x_next = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("F", [x, tau, v_c], [x_next], ["x", "tau", "v_c"], ["x_next"])
