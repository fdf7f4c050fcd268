"""The one place that states the project's conventions.

Frames
------
World frame ``W`` (the station module): right-handed, ``x`` along the
module's long axis, ``z`` "up" by the crew's convention. There is no
gravity; "up" only names an axis. The module's interior is an axis-aligned
box given by its world config; the default spans x in [-4, 4], y in [-3, 3],
z in [-1, 5] m, big enough for the paper's manoeuvre from (0, 0, 1) to
(1, 2, 4).

Body frame ``B`` of a vehicle: origin at its centre of mass, ``z`` along the
normal of the rotor plane (the axis of the two docking ports, ``+z`` = top
port), ``x`` towards rotor 1 (``theta_1 = 0``), as in the paper (Sec. III).

Rotations
---------
``R`` maps body vectors into the world: ``v_W = R @ v_B``. Quaternions are
Hamilton, **scalar first** ``(w, x, y, z)`` (MuJoCo's order), unit norm, and
describe the same body-to-world rotation. Angular velocity ``omega`` is in
the body frame (as in the paper's ``R_dot = R S(omega)``). Euler angles,
where a user gives them, are intrinsic XYZ in degrees (the paper's
"XYZ Euler angles"): ``R = Rx(roll) @ Ry(pitch) @ Rz(yaw)``.

Wrenches and commands
---------------------
A wrench is the 6-vector ``[F; M]`` in the body frame about the centre of
mass (newtons, newton-metres). Rotor commands are ``u_i = n_i^2 / n_max^2``,
signed (reversible propellers), bounded ``|u_i| <= 1``. The effectiveness
(actuation) matrix ``A`` maps commands to wrench: ``[F; M] = A u``.

Attitude error
--------------
Lee 2012's exponentially convergent error as the paper writes it:
``e_R = vee(R_d^T R - R^T R_d) / (2 sqrt(1 + tr(R_d^T R)))`` and
``e_omega = omega - R^T R_d omega_d``.
"""

from __future__ import annotations

QUATERNION_ORDER = "wxyz"
EULER_ORDER = "XYZ"  # intrinsic, degrees at the user-facing edges
DEFAULT_KEY_ROOT = "cobot"
