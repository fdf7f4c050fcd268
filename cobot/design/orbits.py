"""Spin-sign patterns modulo the symmetries of the radial layout.

A design is ``(phi, w)``: tilt angles ``phi_i`` and spin signs ``w_i`` of the
rotors at azimuths ``theta_i = 2 pi i / N``. Three maps send a design to one
with the same ``F^max`` and ``M^max`` (the tests check each numerically):

* rotation by ``k`` positions, ``(phi_j, w_j) -> (phi_{j+k}, w_{j+k})``: the
  same vehicle turned by ``2 pi k / N`` about its ``z`` axis;
* reversal, ``(phi_j, w_j) -> (phi_{-j}, w_{-j})``: the vehicle turned by pi
  about the in-plane ``x`` axis (rotor 1's arm). Every thrust axis comes out
  reversed, which only negates its column of ``A``; the command box
  ``[-1, 1]`` is symmetric, so the attainable set is unchanged;
* negation, ``(phi, w) -> (-phi, -w)``: the mirror image in the rotor plane.
  A mirror reverses the sense of every spin, and the box ``|phi| <= phi_max``
  is symmetric, so the problem is unchanged.

Flipping ``w`` alone (``phi`` fixed) is *not* a symmetry in general.

The paper enumerates the 2^6 = 64 sign patterns modulo rotation: 14 orbits.
Adding reversal and negation (a group of order 4N acting on designs) merges
them into 8 classes, so the optimiser need only search 8 sign patterns, each
over the whole ``phi`` box. The 14-orbit enumeration stays available
(:func:`rotation_orbits`) for the paper's method.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
Signs = tuple[int, ...]


@dataclass(frozen=True)
class Symmetry:
    """One element of the design symmetry group: rotate, then reverse, then negate."""

    shift: int
    reverse: bool
    negate: bool


def symmetries(n: int = 6) -> tuple[Symmetry, ...]:
    """All ``4 n`` symmetries of an ``n``-rotor radial layout."""
    return tuple(
        Symmetry(k, rev, neg) for neg in (False, True) for rev in (False, True) for k in range(n)
    )


def _index(n: int, g: Symmetry) -> NDArray[np.int64]:
    # New position j takes old position idx[j].
    j = np.arange(n)
    if g.reverse:
        j = (-j) % n
    return (j + g.shift) % n


def apply(phi: ArrayLike, w: ArrayLike, g: Symmetry) -> tuple[Array, NDArray[np.int64]]:
    """Image of the design ``(phi, w)`` (each shape (n,)) under ``g``."""
    phi = np.asarray(phi, dtype=float)
    w = np.asarray(w, dtype=np.int64)
    idx = _index(phi.shape[-1], g)
    sign = -1 if g.negate else 1
    return sign * phi[..., idx], sign * w[..., idx]


def _apply_signs(w: Signs, g: Symmetry) -> Signs:
    idx = _index(len(w), g)
    sign = -1 if g.negate else 1
    return tuple(sign * w[i] for i in idx)


@cache
def rotation_orbits(n: int = 6) -> tuple[tuple[Signs, ...], ...]:
    """Sign patterns modulo rotation (the paper's orbits; 14 for ``n = 6``).

    Each orbit is sorted and the list is sorted by its first (smallest) member,
    which serves as its representative.
    """
    return _orbits(n, tuple(g for g in symmetries(n) if not g.reverse and not g.negate))


@dataclass(frozen=True)
class SpinClass:
    """Sign patterns equivalent under rotation, reversal and negation."""

    index: int
    representative: Signs  # the smallest member (-1 < 1)
    members: tuple[Signs, ...]
    rotation_orbits: tuple[Signs, ...]  # representatives of the paper's orbits merged here

    @property
    def label(self) -> str:
        return "".join("+" if s > 0 else "-" for s in self.representative)


@cache
def spin_classes(n: int = 6) -> tuple[SpinClass, ...]:
    """Sign patterns modulo the full symmetry group (8 classes for ``n = 6``)."""
    orbit_reps = [o[0] for o in rotation_orbits(n)]
    out = []
    for i, members in enumerate(_orbits(n, symmetries(n))):
        merged = tuple(r for r in orbit_reps if r in members)
        out.append(SpinClass(i, members[0], members, merged))
    return tuple(out)


def _orbits(n: int, group: tuple[Symmetry, ...]) -> tuple[tuple[Signs, ...], ...]:
    if n < 1:
        raise ValueError(f"number of rotors must be >= 1, got {n}")
    seen: set[Signs] = set()
    orbits = []
    for w in itertools.product((-1, 1), repeat=n):
        if w in seen:
            continue
        orbit = tuple(sorted({_apply_signs(w, g) for g in group}))
        seen.update(orbit)
        orbits.append(orbit)
    return tuple(sorted(orbits))


def class_of(w: ArrayLike) -> SpinClass:
    """The :class:`SpinClass` that contains the sign pattern ``w``."""
    key = tuple(int(s) for s in np.asarray(w).ravel())
    for c in spin_classes(len(key)):
        if key in c.members:
            return c
    raise ValueError(f"w must contain only -1 and 1, got {key}")


def canonical(phi: ArrayLike, w: ArrayLike, decimals: int = 9) -> tuple[Array, Signs]:
    """The symmetric image of ``(phi, w)`` with ``w`` its class representative.

    Among the images with that ``w`` (the stabiliser of the representative),
    the one whose ``phi`` (rounded to ``decimals``) is lexicographically
    largest is returned, so the first angle is positive when it can be. This
    makes reported designs comparable with the paper's table, which lists
    ``w = (-1, 1, -1, 1, -1, 1)`` and ``phi_1 > 0``.
    """
    phi = np.asarray(phi, dtype=float)
    rep = class_of(w).representative
    best: tuple[tuple[float, ...], Array] | None = None
    for g in symmetries(phi.shape[-1]):
        p2, w2 = apply(phi, w, g)
        if tuple(int(s) for s in w2) != rep:
            continue
        key = tuple(np.round(p2, decimals).tolist())
        if best is None or key > best[0]:
            best = (key, p2)
    assert best is not None  # rep is in the orbit of w by construction
    return best[1], rep
