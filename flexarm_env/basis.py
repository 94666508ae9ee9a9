"""The one basis every modal coordinate an env reports is read in: the nominal model's mode shapes.

A plant is simulated in its own clamped-mass modes, which depend on its tip loads (the payload; on an arm, the
distal links and motors lumped at each link's tip): the same deflection of a heavier-payload plant has other modal
coordinates than the nominal model's. The observation and ``info`` report every plant's deflection in the *nominal*
model's shapes instead, as a sensor with one calibration would. For link i with deflection field
``w_i(x) = sum_b phi^p_ib(x) q^p_ib`` (the plant's shapes and coordinates), the reported coordinates are its
least-squares projection onto the nominal shapes in the nominal model's mass inner product,

    q_ia = <phi^n_ia, w_i>_n = int_0^L rho phi^n_ia w_i dx + m_t phi^n_ia(L) w_i(L) + J_t phi^n_ia'(L) w_i'(L),

with the nominal link's beam density rho and tip loads (m_t, J_t), in which the nominal clamped-mass shapes are
orthonormal (so the projection needs no Gram matrix and is the same whatever the plant). A link of m_i plant modes
reports m_i coordinates, on the nominal shapes 1..m_i (the nominal model's own modes and, for a plant with more
modes, the next nominal clamped-mass shapes): ``q = T q^p`` with one square block ``T_i`` per link. The observation
holds the first ``n_i`` of them (the nominal model's modes). A plant whose link has the nominal geometry and tip
loads has ``T_i = I`` exactly, so the nominal plant's observation is its state.

A plant link of another length is read at the same fraction of its length (``x_p = x L_p / L_n``), its tip
deflection and slope at its own tip.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np

from flexarm_env.modes import legendre_nodes, modal_geometry

__all__ = ["link_basis", "observation_basis", "basis_column", "to_plant_coordinates"]


def _geometry_key(link: Any) -> tuple[float, float, float, float]:
    """What a link's clamped-mass shapes depend on: (length [m], beam mass [kg], tip mass [kg], tip inertia
    [kg m^2])."""
    p = link.params
    return (float(p.length), float(p.beam_mass), float(link.tip_mass), float(link.tip_inertia))


def link_basis(nominal_link: Any, plant_link: Any) -> np.ndarray:
    """``T_i`` (m, m) for a link of m plant modes: row a holds the projection of each plant mode onto nominal shape a
    (the module docstring) [-]. ``nominal_link``, ``plant_link``: a model's ``links`` entries
    (:class:`~flexarm_env.arm.LinkModes`)."""
    T = _cached_link_basis(_geometry_key(nominal_link), _geometry_key(plant_link), int(plant_link.n_modes))
    return T.copy()


@lru_cache(maxsize=4096)
def _cached_link_basis(nominal: tuple[float, ...], plant: tuple[float, ...], m: int) -> np.ndarray:
    if m == 0:
        return np.zeros((0, 0))
    if nominal == plant:
        return np.eye(m)  # the same shapes (one cache entry): exactly the identity
    L_n, mb_n, mt, Jt = nominal
    L_p = plant[0]
    phi_n = modal_geometry(*nominal, m).shapes
    phi_p = modal_geometry(*plant, m).shapes
    xi, wi = legendre_nodes(48 + 12 * m)  # on [0, 1]
    T = mb_n * (phi_n(xi * L_n).T * wi) @ phi_p(xi * L_p)
    T += mt * np.outer(phi_n(L_n), phi_p(L_p)) + Jt * np.outer(phi_n(L_n, 1), phi_p(L_p, 1))
    T.setflags(write=False)
    return T


def observation_basis(plant_model: Any, nominal_model: Any) -> tuple[np.ndarray, ...]:
    """Each link's block ``T_i`` for a plant model read through a nominal model of the same robot."""
    if plant_model.n_links != nominal_model.n_links:
        raise ValueError(f"a plant of {plant_model.n_links} links read through a model of {nominal_model.n_links}")
    return tuple(link_basis(n, p) for n, p in zip(nominal_model.links, plant_model.links, strict=True))


def basis_column(plant_model: Any, nominal_model: Any | None) -> np.ndarray:
    """The blocks row-major, link after link: the plant table's ``basis`` field (the identity without a nominal
    model)."""
    if nominal_model is None:
        return np.concatenate([np.eye(m).ravel() for m in plant_model.modes_per_link])
    return np.concatenate([b.ravel() for b in observation_basis(plant_model, nominal_model)])


def to_plant_coordinates(blocks: tuple[np.ndarray, ...], q: np.ndarray) -> np.ndarray:
    """The plant's own modal coordinates of the nominal-basis coordinates ``q`` (all links; or rates): ``T_i^-1 q_i``
    link by link."""
    out, start = np.empty_like(np.asarray(q, dtype=float)), 0
    for T in blocks:
        m = T.shape[0]
        out[start : start + m] = np.linalg.solve(T, q[start : start + m]) if m else q[start : start + m]
        start += m
    return out
