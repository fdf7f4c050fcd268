"""Vehicle model: rotors, propellers, mass properties and the actuation matrix.

The paper's propulsion model (Roque & Ventura, Sec. III): rotor ``i`` sits at
``r_i`` (from the centre of mass) with unit axis ``u_i`` and spin sign ``w_i``.
A command ``u`` (``= n^2 / n_max^2``, signed, ``|u| <= 1``) gives thrust
``f = K1 u`` along ``u_i`` and reaction torque ``tau = w K2 u``, so rotor ``i``
contributes the column

    a_i = [ K1 u_i ;  K1 r_i x u_i - w_i K2 u_i ]

and the body wrench is ``A @ u`` with ``A = [a_1 .. a_N]`` (6 x N). This works
for any number and layout of rotors, and for several rigid bodies joined
together (:func:`combine`), so a stack of two CoBots is a 6 x 12 matrix.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot.so3 import quat_to_rot

Array = NDArray[np.float64]


# ---------------------------------------------------------------------------
# Propellers (blade-element / momentum theory constants)
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Propeller:
    """A propeller and its motor's speed limit.

    ``K1 = rho D^4 C_T`` and ``K2 = rho D^5 C_P / (2 pi)`` (paper eq. 5) for
    ``u = n^2``; with the command normalised to ``|u| <= 1`` at ``n_max`` both
    scale by ``n_max^2``, so ``k1_n`` is the rotor's maximum thrust.
    """

    name: str
    diameter_m: float
    thrust_coefficient: float  # C_T, dimensionless
    power_coefficient: float  # C_P, dimensionless
    max_speed_rev_s: float
    air_density_kg_m3: float = 1.225  # ISS cabin air at 1 atm, ~21 C: 1.2 kg/m^3

    def __post_init__(self) -> None:
        for name in (
            "diameter_m",
            "thrust_coefficient",
            "power_coefficient",
            "max_speed_rev_s",
            "air_density_kg_m3",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"Propeller.{name} must be finite and > 0, got {v!r}")

    @property
    def k1_n(self) -> float:
        """Maximum thrust (N): ``rho D^4 C_T n_max^2``."""
        return (
            self.air_density_kg_m3
            * self.diameter_m**4
            * self.thrust_coefficient
            * (self.max_speed_rev_s**2)
        )

    @property
    def k2_nm(self) -> float:
        """Maximum reaction torque (N m): ``rho D^5 C_P n_max^2 / (2 pi)``."""
        return (
            self.air_density_kg_m3
            * self.diameter_m**5
            * self.power_coefficient
            * self.max_speed_rev_s**2
            / (2.0 * math.pi)
        )

    @property
    def ratio_m(self) -> float:
        """``K2 / K1 = D C_P / (2 pi C_T)`` in metres (paper: about 0.01 for 4 inch)."""
        return self.k2_nm / self.k1_n

    @property
    def rated_power_w(self) -> float:
        """Shaft power at full speed, ``C_P rho n^3 D^5`` (W)."""
        return (
            self.power_coefficient
            * self.air_density_kg_m3
            * self.max_speed_rev_s**3
            * self.diameter_m**5
        )


#: 4-inch (0.1016 m) propeller. C_T = 0.11 and C_P = 0.068 are typical of the
#: small propellers in the UIUC Propeller Data Site, Vol. 2 (the paper's
#: source), and give K2/K1 = 0.00999 m, the paper's "approximately 0.01".
#: 300 rev/s (18,000 rpm) is a usual top speed for 4-inch reversible motors;
#: it gives 1.29 N per rotor and ~24 W shaft power at full command.
PROPELLER_4IN = Propeller(
    name="4in",
    diameter_m=0.1016,
    thrust_coefficient=0.11,
    power_coefficient=0.068,
    max_speed_rev_s=300.0,
)


# ---------------------------------------------------------------------------
# Rotors and the actuation matrix
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Rotor:
    """One rotor in its body's frame."""

    position_m: tuple[float, float, float]
    axis: tuple[float, float, float]  # unit vector of positive thrust
    spin: int  # w_i: -1 or +1
    k1_n: float
    k2_nm: float

    def __post_init__(self) -> None:
        if self.spin not in (-1, 1):
            raise ValueError(f"Rotor.spin must be -1 or 1, got {self.spin!r}")
        a = np.asarray(self.axis, dtype=float)
        if a.shape != (3,) or not np.all(np.isfinite(a)) or abs(np.linalg.norm(a) - 1) > 1e-9:
            raise ValueError(f"Rotor.axis must be a finite unit 3-vector, got {self.axis!r}")
        p = np.asarray(self.position_m, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"Rotor.position_m must be a finite 3-vector, got {self.position_m!r}")
        if not (self.k1_n > 0 and self.k2_nm >= 0):
            raise ValueError("Rotor.k1_n must be > 0 and Rotor.k2_nm >= 0")


def actuation_columns(
    positions_m: ArrayLike,
    axes: ArrayLike,
    spins: ArrayLike,
    k1_n: ArrayLike = 1.0,
    k2_nm: ArrayLike = 0.0,
) -> Array:
    """Actuation matrix from per-rotor arrays; broadcasts over leading axes.

    Parameters
    ----------
    positions_m : (..., N, 3) rotor positions relative to the centre of mass.
    axes : (..., N, 3) unit thrust axes.
    spins : (..., N) spin signs ``w_i``.
    k1_n, k2_nm : scalar or (..., N) thrust and torque constants.

    Returns
    -------
    (..., 6, N) array ``A`` with column ``[K1 u; K1 r x u - w K2 u]``.
    """
    r = np.asarray(positions_m, dtype=float)
    u = np.asarray(axes, dtype=float)
    w = np.asarray(spins, dtype=float)[..., None]
    k1 = np.asarray(k1_n, dtype=float)[..., None]
    k2 = np.asarray(k2_nm, dtype=float)[..., None]
    force = k1 * u
    torque = k1 * np.cross(r, u) - w * k2 * u
    return np.swapaxes(np.concatenate([force, torque], axis=-1), -1, -2)


def hexarotor_geometry(
    phi_rad: ArrayLike, d_m: float, theta_rad: ArrayLike | None = None
) -> tuple[Array, Array]:
    """Rotor positions and axes of the paper's radial layout (paper eq. 6).

    Parameters
    ----------
    phi_rad : (..., N) tilt angles.
    d_m : distance of every rotor from the centre of mass.
    theta_rad : (N,) azimuths; default ``(i - 1) pi / 3`` for N = 6 (eq. 9),
        ``2 pi (i - 1) / N`` in general.

    Returns
    -------
    positions (..., N, 3), axes (..., N, 3)
    """
    phi = np.asarray(phi_rad, dtype=float)
    n = phi.shape[-1]
    theta = (2 * np.pi * np.arange(n) / n) if theta_rad is None else np.asarray(theta_rad, float)
    st, ct = np.sin(theta), np.cos(theta)
    sp, cp = np.sin(phi), np.cos(phi)
    axes = np.stack([st * sp, -ct * sp, cp], axis=-1)
    pos = np.stack([d_m * ct, d_m * st, np.zeros_like(theta)], axis=-1)
    pos = np.broadcast_to(pos, axes.shape)
    return pos, axes


def hexarotor_matrix(
    phi_rad: ArrayLike,
    spins: ArrayLike,
    d_m: float = 0.16,
    ratio_m: float = 0.01,
    theta_rad: ArrayLike | None = None,
) -> Array:
    """Dimensionless (divided by K1) actuation matrix of the radial layout.

    This is the paper's Sec. IV matrix, a function of ``d`` and ``K2/K1``
    only. Broadcasts over leading axes of ``phi_rad`` and ``spins``.

    Returns
    -------
    (..., 6, N) array.
    """
    pos, axes = hexarotor_geometry(phi_rad, d_m, theta_rad)
    return actuation_columns(pos, axes, spins, 1.0, ratio_m)


def hexarotor_rotors(
    phi_deg: Sequence[float],
    spins: Sequence[int],
    d_m: float,
    propeller: Propeller,
    theta_deg: Sequence[float] | None = None,
) -> tuple[Rotor, ...]:
    """Rotors of the radial layout with a real propeller (angles in degrees)."""
    if len(phi_deg) != len(spins):
        raise ValueError(f"phi has {len(phi_deg)} angles but w has {len(spins)} signs")
    if theta_deg is not None and len(theta_deg) != len(phi_deg):
        raise ValueError(f"theta has {len(theta_deg)} angles but phi has {len(phi_deg)}")
    theta = None if theta_deg is None else np.radians(theta_deg)
    pos, axes = hexarotor_geometry(np.radians(phi_deg), d_m, theta)
    return tuple(
        Rotor(tuple(map(float, p)), tuple(map(float, a)), int(w), propeller.k1_n, propeller.k2_nm)
        for p, a, w in zip(pos, axes, spins, strict=True)
    )


# ---------------------------------------------------------------------------
# Mass properties and vehicles
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class MassProperties:
    """Mass, centre of mass (body frame) and inertia about the centre of mass."""

    mass_kg: float
    com_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    inertia_kg_m2: tuple[tuple[float, float, float], ...] = (
        (1.0, 0.0, 0.0),
        (0.0, 1.0, 0.0),
        (0.0, 0.0, 1.0),
    )

    def __post_init__(self) -> None:
        if not (math.isfinite(self.mass_kg) and self.mass_kg > 0):
            raise ValueError(f"mass_kg must be finite and > 0, got {self.mass_kg!r}")
        j = self.inertia
        if j.shape != (3, 3) or not np.allclose(j, j.T, atol=1e-12):
            raise ValueError("inertia_kg_m2 must be a symmetric 3x3 matrix")
        ev = np.linalg.eigvalsh(j)
        if ev.min() <= 0:
            raise ValueError(f"inertia_kg_m2 must be positive definite (eigenvalues {ev})")
        # Triangle inequality of principal moments: a physical body.
        if ev[0] + ev[1] < ev[2] * (1 - 1e-9):
            raise ValueError(f"inertia_kg_m2 violates the triangle inequality (eigenvalues {ev})")

    @property
    def com(self) -> Array:
        return np.asarray(self.com_m, dtype=float)

    @property
    def inertia(self) -> Array:
        return np.asarray(self.inertia_kg_m2, dtype=float)

    @staticmethod
    def solid_cylinder(mass_kg: float, radius_m: float, height_m: float) -> MassProperties:
        """Uniform solid cylinder about its centre, axis along body z."""
        ixx = mass_kg * (3 * radius_m**2 + height_m**2) / 12.0
        izz = mass_kg * radius_m**2 / 2.0
        return MassProperties(mass_kg, (0.0, 0.0, 0.0), ((ixx, 0, 0), (0, ixx, 0), (0, 0, izz)))

    @staticmethod
    def solid_sphere(mass_kg: float, radius_m: float) -> MassProperties:
        i = 0.4 * mass_kg * radius_m**2
        return MassProperties(mass_kg, (0.0, 0.0, 0.0), ((i, 0, 0), (0, i, 0), (0, 0, i)))


@dataclass(frozen=True)
class Port:
    """A docking port: a point on the body and its outward axis (body frame)."""

    name: str
    position_m: tuple[float, float, float]
    axis: tuple[float, float, float]


@dataclass(frozen=True)
class Vehicle:
    """A rigid body with rotors (possibly none) and docking ports.

    Rotor positions and port poses are in the body frame, whose origin is the
    reference point of the body; ``mass.com_m`` need not be at the origin.
    """

    name: str
    mass: MassProperties
    rotors: tuple[Rotor, ...] = ()
    ports: tuple[Port, ...] = ()
    radius_m: float = 0.2  # collision envelope: cylinder radius
    height_m: float = 0.28  # collision envelope: cylinder height
    screen_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    camera_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    extra: dict[str, float] = field(default_factory=dict, compare=False, hash=False)

    @property
    def n_rotors(self) -> int:
        return len(self.rotors)

    def effectiveness(self, com_m: ArrayLike | None = None) -> Array:
        """Actuation matrix ``A`` (6 x N) about ``com_m`` (default: own centre of mass)."""
        c = self.mass.com if com_m is None else np.asarray(com_m, dtype=float)
        if not self.rotors:
            return np.zeros((6, 0))
        pos = np.array([r.position_m for r in self.rotors]) - c
        axes = np.array([r.axis for r in self.rotors])
        spins = np.array([r.spin for r in self.rotors])
        k1 = np.array([r.k1_n for r in self.rotors])
        k2 = np.array([r.k2_nm for r in self.rotors])
        return actuation_columns(pos, axes, spins, k1, k2)

    def port(self, name: str) -> Port:
        for p in self.ports:
            if p.name == name:
                return p
        raise KeyError(f"{self.name} has no port {name!r} (has {[p.name for p in self.ports]})")

    def with_rotors_removed(self, failed: Sequence[int]) -> Vehicle:
        """The same vehicle with the rotors at indices ``failed`` taken out."""
        bad = set(failed)
        for i in bad:
            if not 0 <= i < self.n_rotors:
                raise ValueError(f"rotor index {i} out of range 0..{self.n_rotors - 1}")
        return replace(self, rotors=tuple(r for i, r in enumerate(self.rotors) if i not in bad))


#: The paper's selected design (Table "selected").
SELECTED_THETA_DEG = (0.0, 60.0, 120.0, 180.0, 240.0, 300.0)
SELECTED_PHI_DEG = (55.0, -55.0, 55.0, -55.0, 55.0, -55.0)
SELECTED_SPINS = (-1, 1, -1, 1, -1, 1)


def space_cobot(
    name: str = "cobot",
    mass_kg: float = 6.05,
    arm_length_m: float = 0.16,
    propeller: Propeller = PROPELLER_4IN,
    phi_deg: Sequence[float] = SELECTED_PHI_DEG,
    spins: Sequence[int] = SELECTED_SPINS,
    radius_m: float = 0.21,
    height_m: float = 0.28,
) -> Vehicle:
    """The Space CoBot of the paper.

    Mass 6.05 kg (paper Sec. VI) and the selected rotor layout (phi +-55 deg,
    w alternating from -1) at ``d = 0.16`` m. The paper gives no inertia; we
    use a uniform solid cylinder of the vehicle's envelope: radius 0.21 m (arm
    0.16 m plus the 4-inch propeller's 0.05 m radius) and height 0.28 m (the
    propulsion ring plus the backbone stack of battery, core, screen and arm
    modules in the paper's Fig. 2). This gives Jxx = Jyy = 0.106 kg m^2,
    Jzz = 0.133 kg m^2: "almost diagonal due to its symmetry", as the paper
    says of its own. The two docking ports sit on the body z axis at the top
    and bottom faces; the screen and camera look along body +x.
    """
    mass = MassProperties.solid_cylinder(mass_kg, radius_m, height_m)
    rotors = hexarotor_rotors(phi_deg, spins, arm_length_m, propeller, SELECTED_THETA_DEG)
    h = height_m / 2.0
    ports = (
        Port("top", (0.0, 0.0, h), (0.0, 0.0, 1.0)),
        Port("bottom", (0.0, 0.0, -h), (0.0, 0.0, -1.0)),
    )
    return Vehicle(name, mass, rotors, ports, radius_m, height_m)


# ---------------------------------------------------------------------------
# Rigidly joined bodies
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Assembly:
    """Several bodies rigidly joined, expressed in the frame of the first one.

    ``rotors`` lists every member's rotors in member order, so the columns of
    :meth:`effectiveness` are member 0's rotors, then member 1's, ... and
    ``rotor_owner[j]`` names the member of column ``j``.
    """

    members: tuple[str, ...]
    mass: MassProperties
    rotors: tuple[Rotor, ...]
    rotor_owner: tuple[str, ...]

    def effectiveness(self) -> Array:
        """6 x N actuation matrix about the combined centre of mass."""
        return Vehicle("assembly", self.mass, self.rotors).effectiveness()


def combine_mass(parts: Sequence[tuple[MassProperties, ArrayLike, ArrayLike]]) -> MassProperties:
    """Combined mass properties of rigidly joined bodies.

    Parameters
    ----------
    parts : sequence of (mass properties, position (3,), quaternion wxyz (4,))
        Each body's pose in the common frame.

    Returns
    -------
    MassProperties in the common frame, inertia about the combined centre of
    mass (parallel-axis theorem: ``J = sum R J_i R^T + m_i (|d|^2 I - d d^T)``).
    """
    if not parts:
        raise ValueError("combine_mass needs at least one body")
    masses = np.array([mp.mass_kg for mp, _, _ in parts])
    rots = [quat_to_rot(q) for _, _, q in parts]
    coms = np.array(
        [np.asarray(p, float) + r @ mp.com for (mp, p, _), r in zip(parts, rots, strict=True)]
    )
    total = float(masses.sum())
    com = masses @ coms / total
    inertia = np.zeros((3, 3))
    for (mp, _, _), r, c, m in zip(parts, rots, coms, masses, strict=True):
        d = c - com
        inertia += r @ mp.inertia @ r.T + m * (d @ d * np.eye(3) - np.outer(d, d))
    inertia = 0.5 * (inertia + inertia.T)
    return MassProperties(
        total, tuple(map(float, com)), tuple(tuple(map(float, row)) for row in inertia)
    )


def transform_rotor(rotor: Rotor, position_m: ArrayLike, quat_wxyz: ArrayLike) -> Rotor:
    """A rotor re-expressed in a frame where its body sits at the given pose."""
    r = quat_to_rot(quat_wxyz)
    p = np.asarray(position_m, float) + r @ np.asarray(rotor.position_m)
    a = r @ np.asarray(rotor.axis)
    a = a / np.linalg.norm(a)
    return replace(rotor, position_m=tuple(map(float, p)), axis=tuple(map(float, a)))


def combine(
    members: Sequence[tuple[Vehicle, ArrayLike, ArrayLike]],
) -> Assembly:
    """Join vehicles (and payloads: vehicles without rotors) rigidly.

    Parameters
    ----------
    members : sequence of (vehicle, position (3,), quaternion wxyz (4,)), each
        member's body-frame pose in the common frame (usually the first
        member's body frame, i.e. the first pose is the identity).
    """
    mass = combine_mass([(v.mass, p, q) for v, p, q in members])
    rotors: list[Rotor] = []
    owners: list[str] = []
    for v, p, q in members:
        for rot in v.rotors:
            rotors.append(transform_rotor(rot, p, q))
            owners.append(v.name)
    return Assembly(tuple(v.name for v, _, _ in members), mass, tuple(rotors), tuple(owners))
