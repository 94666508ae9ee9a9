"""What reading every plant in the nominal model's mode shapes costs and buys (flexarm_env.basis).

    PYTHONPATH=. python benchmarks/basis_accuracy.py --json docs/results/benchmarks/basis_accuracy.json

1. **The tip deflection reconstructed from the observation**, ``phi_n(L) . q`` with the nominal shapes, against the
   plant's own ``info["tip_deflection"]``, under the composite: the RMS error relative to the deflection's RMS,
   per link, on TEST plants of the one-link arm's randomised ``payload`` at ``hard`` and of the arm's at ``medium``
   (targets: within 3 %).
2. **How well the nominal shapes hold each plant mode** over the hard ranges of ``payload``, ``stiffness`` and
   ``combined`` (a grid of plants, both robots): the part of the mode outside the nominal shapes' span, in the
   nominal mass norm, and the error of its tip deflection read back, per mode.
3. **What the other choice would cost**: the plant simulated on the nominal shapes as admissible functions
   (Rayleigh-Ritz with the plant's own mass and stiffness integrals): its frequencies against the plant's exact
   clamped-mass ones. The simulator keeps each plant's own modes, so its frequencies are exact.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
from scipy.linalg import eigh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _record import save  # noqa: E402  (benchmarks/_record.py: results with the machine and versions)

from baselines import CompositeController  # noqa: E402
from flexarm_env import SCENARIOS, TEST_SEEDS, ArmParams, FlexLinkParams, arm_model, modal_model  # noqa: E402
from flexarm_env.basis import observation_basis  # noqa: E402
from flexarm_env.modes import legendre_nodes, modal_geometry  # noqa: E402
from flexarm_env.scenarios import apply_draw  # noqa: E402


def reconstruction(env_id: str, level: str, seeds: list[int]) -> list[list[float]]:
    """Per plant, each link's relative RMS error of ``phi_n(L) . q_obs`` against the true tip deflection."""
    out = []
    for seed in seeds:
        env = gym.make(env_id, scenario="payload", level=level, randomize=True)
        u = env.unwrapped
        ctrl = CompositeController.for_env(env)
        obs, info = env.reset(seed=seed)
        s, links = u.obs_slices["q"], u.nominal_model.links
        starts = np.cumsum([0, *(link.n_modes for link in links)])
        rec, true, done = [], [], False
        while not done:
            obs, _, term, trunc, info = env.step(ctrl.predict(obs)[0])
            done = term or trunc
            q = obs[s].astype(float)
            rec.append([link.phi_tip @ q[a:b] for link, a, b in zip(links, starts, starts[1:], strict=False)])
            true.append(np.atleast_1d(info["tip_deflection"]))
        rec, true = np.array(rec), np.array(true)
        out.append(np.sqrt(((rec - true) ** 2).mean(0) / (true**2).mean(0)).tolist())
        print(f"  {env_id} payload {level} seed {seed}: {np.round(100 * np.array(out[-1]), 4)} % "
              f"({len(rec)} steps{', ended' if term else ''})")  # fmt: skip
    return out


def _inner(link, f, g, fl, gl, dfl, dgl):
    """The mass inner product of a link (its beam density and tip loads) of shape samples on [0, 1] x L."""
    xi, wi = legendre_nodes(96)
    return (
        link.params.beam_mass * (f.T * wi) @ g
        + link.tip_mass * np.outer(fl, gl)
        + link.tip_inertia * np.outer(dfl, dgl)
    )


def mode_residuals(nominal_model, plant_model) -> dict[str, list[float]]:
    """Per plant mode (all links): the norm of its part outside the nominal shapes (1..m), relative, and the error
    of its tip deflection read back through the basis."""
    xi, _ = legendre_nodes(96)
    residual, tip = [], []
    blocks = observation_basis(plant_model, nominal_model)
    for n_link, p_link, T in zip(nominal_model.links, plant_model.links, blocks, strict=True):
        m = p_link.n_modes
        L = n_link.params.length
        phi_n = modal_geometry(L, n_link.params.beam_mass, n_link.tip_mass, n_link.tip_inertia, m).shapes
        phi_p = p_link.shapes
        back = phi_n(xi * L) @ T  # each plant mode as read back (column b)
        diff = phi_p(xi * L) - back
        d_tip = phi_p(L) - phi_n(L) @ T
        d_slope = phi_p(L, 1) - phi_n(L, 1) @ T
        norm2 = np.diag(_inner(n_link, diff, diff, d_tip, d_tip, d_slope, d_slope))
        full2 = np.diag(_inner(n_link, phi_p(xi * L), phi_p(xi * L), phi_p(L), phi_p(L), phi_p(L, 1), phi_p(L, 1)))
        residual += np.sqrt(norm2 / full2).tolist()
        tip += (np.abs(d_tip) / np.abs(phi_p(L))).tolist()
    return {"outside_span": residual, "tip_error": tip}


def ritz_frequency_errors(nominal_model, plant_model) -> list[float]:
    """The plant on the nominal shapes (Rayleigh-Ritz, each link clamped with its tip loads): the relative error of
    its clamped-mass frequencies against the plant's exact ones."""
    xi, wi = legendre_nodes(96)
    out = []
    for n_link, p_link in zip(nominal_model.links, plant_model.links, strict=True):
        m = p_link.n_modes
        L = n_link.params.length
        phi = modal_geometry(L, n_link.params.beam_mass, n_link.tip_mass, n_link.tip_inertia, m).shapes
        f, fl, dfl = phi(xi * L), phi(L), phi(L, 1)
        M = _inner(p_link, f, f, fl, fl, dfl, dfl)
        K = p_link.params.flexural_rigidity * L * ((phi(xi * L, 2).T * wi) @ phi(xi * L, 2))
        omega = np.sqrt(eigh(K, M, eigvals_only=True))
        out += (omega / p_link.omega - 1.0).tolist()
    return out


def plant_grid(params, scenario: str, level: str, points: int = 3):
    """The plants at the corners and centre lines of the scenario's ranges at ``level`` (its parameter draws)."""
    base = SCENARIOS[scenario].plant(level, params)
    shape_keys = ("payload_mass", "ei_scale", "hub_scale")  # the draws that change a link's tip loads or EI
    ranges = {k: v for k, v in SCENARIOS[scenario].ranges(level, params).items() if k in shape_keys}
    axes = [np.linspace(lo, hi, points) for lo, hi in ranges.values()]
    for values in itertools.product(*axes):
        yield apply_draw(base, params, dict(zip(ranges, values, strict=True)))


def static_accuracy() -> dict[str, dict[str, float]]:
    out = {}
    for name, params, build in (("FlexLink-v0", FlexLinkParams(), modal_model), ("FlexArm-v0", ArmParams(), arm_model)):
        for scenario in ("payload", "stiffness", "combined"):
            worst = {"outside_span_mode1": 0.0, "tip_error_mode1": 0.0, "outside_span_any": 0.0,
                     "ritz_frequency_error_any": 0.0, "ritz_frequency_error_mode1": 0.0}  # fmt: skip
            for spec in plant_grid(params, scenario, "hard"):
                modes = 2 if spec.n_modes is None else spec.n_modes
                plant = build(spec.params or params, modes)
                nominal = build(params, 2)
                r = mode_residuals(nominal, plant)
                ritz = ritz_frequency_errors(nominal, plant)
                firsts = np.cumsum([0, *plant.modes_per_link])[:-1]
                worst["outside_span_mode1"] = max(
                    worst["outside_span_mode1"], max(r["outside_span"][i] for i in firsts)
                )
                worst["tip_error_mode1"] = max(worst["tip_error_mode1"], max(r["tip_error"][i] for i in firsts))
                worst["outside_span_any"] = max(worst["outside_span_any"], max(r["outside_span"]))
                worst["ritz_frequency_error_any"] = max(worst["ritz_frequency_error_any"], max(ritz))
                worst["ritz_frequency_error_mode1"] = max(worst["ritz_frequency_error_mode1"],
                                                          max(ritz[i] for i in firsts))  # fmt: skip
            out[f"{name} {scenario} hard"] = worst
            print(f"{name} {scenario} hard: " + ", ".join(f"{k} {100 * v:.3g} %" for k, v in worst.items()))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--plants", type=int, default=10, help="TEST plants of the one-link reconstruction")
    parser.add_argument("--arm-plants", type=int, default=5, help="TEST plants of the arm's reconstruction")
    parser.add_argument("--json", type=Path, help="write the record here")
    args = parser.parse_args(argv)
    static = static_accuracy()
    link = reconstruction("FlexLink-v0", "hard", list(TEST_SEEDS[: args.plants]))
    arm = reconstruction("FlexArm-v0", "medium", list(TEST_SEEDS[: args.arm_plants]))
    print(f"\ntip reconstruction, worst plant: FlexLink-v0 payload hard {100 * np.max(link):.4f} % (target 3 %); "
          f"FlexArm-v0 payload medium, per link {np.round(100 * np.max(arm, axis=0), 4)} % (target 3 %)")  # fmt: skip
    save(args.json, "basis_accuracy", {"static": static, "reconstruction_link_hard": link,
                                       "reconstruction_arm_medium": arm}, args)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
