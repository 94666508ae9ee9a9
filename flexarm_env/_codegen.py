"""Writes ``_rk4_fused.py``: the RK4 step of ``dynamics._rk4_block`` unrolled for a fixed number of modes.

Why: ``_rk4_block`` handles any n with short loops over the modes outside the loop over envs, so
every partial result goes through a scratch row in memory and each pass is a separate vectorised
loop. With n fixed, the mode loops unroll into straight-line code: one loop over the envs keeps
the whole RK4 step (four right-hand sides) in registers and vectorises across envs, about twice
as fast for n = 2.

The generated code performs exactly the floating-point operations of ``_accel_block`` /
``_rk4_block``, in the same order (sums start from 0.0 as there), so the two agree bit for bit; the
tests check that for every generated n, with and without Coulomb friction and tip force, and that
the committed file is what this generator writes. The Coulomb case has its own functions: with the
flag tested inside the loop (a loop-invariant branch) numba's LLVM pipeline does not split the loop
and the branch-free case no longer vectorises (measured: 53 instead of 17 ns per env-step), so the
generated file repeats itself by design. Regenerate after editing either side::

    python -m flexarm_env._codegen
"""

from __future__ import annotations

from pathlib import Path

FUSED_MODES = (1, 2, 3, 4)  # the mode counts with an unrolled kernel; others use the generic one
TARGET = Path(__file__).with_name("_rk4_fused.py")


def _offsets(n: int) -> dict[str, int]:
    """Row offsets (relative to po) of the plant constants, as in dynamics.pack_plant."""
    o_sig = 1
    o_n = o_sig + n
    o_k = o_n + n * n
    o_c = o_k + n
    o_phi = o_c + n
    o_f = o_phi + n
    return {"sig": o_sig, "N": o_n, "K": o_k, "C": o_c, "phi": o_phi, "f": o_f}


def _accel(n: int, coulomb: bool) -> list[str]:
    """Body of the acceleration function: the operations of dynamics._accel_block, per env."""
    o = _offsets(n)
    qs = ", ".join(f"q{i}" for i in range(n))
    qds = ", ".join(f"qd{i}" for i in range(n))
    name = f"_accel_n{n}" + ("_coulomb" if coulomb else "")
    out = [
        "",
        "",
        '@njit(cache=True, error_model="numpy")',
        f"def {name}(P, po, e, {qs}, thd, {qds}, tau, force):",
        f'    """[theta_dd, q_dd_0{f"..q_dd_{n - 1}" if n > 1 else ""}] of one env ({n} mode{"s" if n > 1 else ""}'
        + ("; with Coulomb friction" if coulomb else "")
        + ')."""',
        "    qnq = 0.0",
        "    qnqd = 0.0",
        "    sg = 0.0",
    ]
    for i in range(n):
        terms = "0.0" + "".join(f" + P[po + {o['N'] + i * n + j}, e] * q{j}" for j in range(n))
        out += [
            f"    nq = {terms}",
            f"    qnq += q{i} * nq",
            f"    qnqd += qd{i} * nq",
            f"    f2_{i} = thd * thd * nq - P[po + {o['K'] + i}, e] * q{i} - P[po + {o['C'] + i}, e] * qd{i}"
            f" + force * P[po + {o['phi'] + i}, e]",
            f"    sg += P[po + {o['sig'] + i}, e] * f2_{i}",
        ]
    f = o["f"]
    out += [
        f"    f1 = tau + force * P[po + {f + 3}, e] - 2.0 * thd * qnqd - P[po + {f}, e] * thd",
        "    a0 = (f1 - sg) / (P[po, e] + qnq)",
    ]
    if coulomb:
        out += [
            f"    fc = P[po + {f + 1}, e] * np.tanh(thd / P[po + {f + 2}, e])",
            "    a0 -= fc / (P[po, e] + qnq)",
        ]
    rets = ", ".join(f"f2_{i} - P[po + {o['sig'] + i}, e] * a0" for i in range(n))
    out.append(f"    return a0, {rets}")
    return out


def _rk4(n: int) -> list[str]:
    """The RK4 step of dynamics._rk4_block, per env, with the stage values in local variables."""
    half = n + 1
    xs = [f"x{i}" for i in range(2 * half)]  # positions x0..xn, velocities x(n+1)..x(2n+1)
    pos, vel = xs[:half], xs[half:]

    def call(fn: str, p: list[str], v: list[str]) -> str:
        args = ", ".join(p[1:]) + ", " + v[0] + ", " + ", ".join(v[1:])
        return f"{fn}(P, po, e, {args}, tau[b], force[b])"

    a = [f"a{i}" for i in range(half)]
    s = [f"s{i}" for i in range(2 * half)]
    y = [f"y{i}" for i in range(half)]  # stage positions
    w = [f"w{i}" for i in range(half)]  # stage velocities
    out = [
        "",
        "",
        '@njit(cache=True, error_model="numpy")',
        f"def rk4_block_n{n}(P, po, X, c0, B, tau, force, coulomb, h):",
        f'    """dynamics._rk4_block for {n} mode{"s" if n > 1 else ""} (same arguments; c0 and B unsigned)."""',
        "    hh = 0.5 * h",
        "    c6 = h / 6.0",
        "    if coulomb:",
        f"        _rk4_loop_n{n}_coulomb(P, po, X, c0, B, tau, force, hh, h, c6)",
        "    else:",
        f"        _rk4_loop_n{n}(P, po, X, c0, B, tau, force, hh, h, c6)",
    ]
    for coulomb in (False, True):
        fn = f"_accel_n{n}" + ("_coulomb" if coulomb else "")
        out += [
            "",
            "",
            '@njit(cache=True, error_model="numpy")',
            f"def _rk4_loop_n{n}{'_coulomb' if coulomb else ''}(P, po, X, c0, B, tau, force, hh, h, c6):",
            "    for b in range(B):",
            "        e = c0 + b",
        ]
        out += [f"        {xs[i]} = X[{i}, e]" for i in range(2 * half)]
        out.append(f"        {', '.join(a)} = {call(fn, pos, vel)}")
        for i in range(half):  # SUM = k1; first stage state
            out += [f"        {s[i]} = {vel[i]}", f"        {s[half + i]} = {a[i]}"]
        # (the stage's hub angle is never needed: the right-hand side does not depend on theta)
        for i in range(half):
            out += [f"        {y[i]} = {pos[i]} + hh * {vel[i]}"] if i else []
            out += [f"        {w[i]} = {vel[i]} + hh * {a[i]}"]
        for step in ("hh", "h"):  # k2 and k3, both weighted 2
            out.append(f"        {', '.join(a)} = {call(fn, y, w)}")
            for i in range(half):
                out += [f"        {s[i]} = {s[i]} + 2.0 * {w[i]}"]
                out += [f"        {s[half + i]} = {s[half + i]} + 2.0 * {a[i]}"]
            for i in range(half):  # the stage velocity w_i is used before it is overwritten
                out += [f"        {y[i]} = {pos[i]} + {step} * {w[i]}"] if i else []
                out += [f"        {w[i]} = {vel[i]} + {step} * {a[i]}"]
        out.append(f"        {', '.join(a)} = {call(fn, y, w)}")
        for i in range(half):
            out += [
                f"        X[{i}, e] = {pos[i]} + c6 * ({s[i]} + {w[i]})",
                f"        X[{half + i}, e] = {vel[i]} + c6 * ({s[half + i]} + {a[i]})",
            ]
    return out


def render() -> str:
    lines = [
        '"""GENERATED by ``python -m flexarm_env._codegen`` (see that module): do not edit.',
        "",
        "``dynamics._rk4_block`` unrolled for a fixed number of modes; bit-identical to it.",
        '"""',
        "",
        "# fmt: off",
        "# ruff: noqa: E501",
        "import numpy as np",
        "from numba import njit",
    ]
    for n in FUSED_MODES:
        lines += _accel(n, False) + _accel(n, True) + _rk4(n)
    return "\n".join(lines) + "\n"


def main() -> None:
    TARGET.write_text(render())
    print(f"wrote {TARGET}")


if __name__ == "__main__":
    main()
