"""What the compiled step is specialised for, said explicitly: the :class:`Variant` record.

A kernel takes a ``Variant`` as its first argument. numba types it as :class:`VariantType`, whose key is the
record's values, so every distinct variant compiles (and is cached) once, and the kernels read its fields as
constants while compiling (:func:`variant_constant`): the robot, its sizes (joints, modes per link) and the few
flags that change the compiled code. Everything else about a task is read at run time from the configuration
record (``layout.CONFIG_DTYPE``).

The flags, and why each is compiled in rather than tested at run time (the benchmark that measures it says so):

* ``extras``: the Coulomb friction and gravity terms of the right-hand side (a tanh and a sine and cosine per
  evaluation). Without them the default env's batched step is faster (``benchmarks/vector_rate.py``); a plant
  with either term under a variant without them is refused, never simulated without them.
* ``shared``: every env of a batch has the same plant, held in one column of the plant array, so the step reads
  one column of constants instead of one per env (``benchmarks/vector_rate.py``, N = 16384).

The sizes are compile-time constants so that the loops over joints and modes unroll and the per-env
temporaries live in fixed-size stack arrays that LLVM keeps in registers, which lets the loop over a block of
envs vectorise.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from numba import types
from numba.core import cgutils
from numba.extending import NativeValue, intrinsic, models, register_model, typeof_impl, unbox

__all__ = ["Variant", "VariantType", "variant_constant", "stack_array"]


@dataclass(frozen=True)
class Variant:
    """The compile-time description of a batch's kernels.

    Attributes
    ----------
    robot : str
        The robot's name (``flexarm_env.robots.Robot.name``).
    joints : int
        Actuated joints.
    modes : tuple of int
        The plant's assumed modes per link.
    obs_modes : tuple of int
        The modes per link the observation holds (the nominal model's), each <= the plant's.
    extras : bool
        The Coulomb friction and gravity terms are compiled in.
    shared : bool
        One plant column for the whole batch.
    terms_module : str
        The module that holds the robot's compiled terms as ``TERMS`` (``flexarm_env.kernels.RobotTerms``).
    sources_digest : str
        A hash of the robot's own source files (``Robot.sources``): part of the key, so that a kernel compiled for
        the robot is cached under its sources and never served once they change.

    Make a variant with its robot's ``Robot.variant``, which fills in the last two.
    """

    robot: str
    joints: int
    modes: tuple[int, ...]
    obs_modes: tuple[int, ...]
    extras: bool = True
    shared: bool = False
    terms_module: str = ""
    sources_digest: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "modes", tuple(int(m) for m in self.modes))
        object.__setattr__(self, "obs_modes", tuple(int(m) for m in self.obs_modes))
        if len(self.obs_modes) != len(self.modes) or any(
            o > m for o, m in zip(self.obs_modes, self.modes, strict=True)
        ):
            raise ValueError(f"obs_modes {self.obs_modes} must have one entry <= the plant's per link {self.modes}")

    @property
    def key(self) -> tuple:
        return (self.robot, self.joints, self.modes, self.obs_modes, bool(self.extras), bool(self.shared),
                self.terms_module, self.sources_digest)  # fmt: skip

    @property
    def dims(self) -> dict[str, int]:
        """The sizes the layouts are declared in (``flexarm_env.layout.Layout``)."""
        return layout_dims(self.joints, self.modes, self.obs_modes)


def layout_dims(joints: int, modes: tuple[int, ...], obs_modes: tuple[int, ...] | None = None) -> dict[str, int]:
    """The named sizes of the layouts for a robot with these joints and modes per link."""
    obs_modes = modes if obs_modes is None else obs_modes
    return {
        "joints": int(joints),
        "links": len(modes),
        "modes": sum(modes),
        "modes_sq": sum(m * m for m in modes),
        "obs_modes": sum(obs_modes),
        "dof": int(joints) + sum(modes),
        "dof_sq": (int(joints) + sum(modes)) ** 2,
    }


class VariantType(types.Type):
    """numba's type of a :class:`Variant`: its values are the type's key, so they are constants in the code."""

    def __init__(self, variant: Variant) -> None:
        self.variant = variant
        super().__init__(name=f"Variant{variant.key}")

    @property
    def key(self):
        return self.variant.key


@typeof_impl.register(Variant)
def _typeof_variant(val, c):
    return VariantType(val)


register_model(VariantType)(models.OpaqueModel)


@unbox(VariantType)
def _unbox_variant(typ, obj, c):
    return NativeValue(c.context.get_dummy_value())


def variant_constant(value_of: Callable[[Variant], Any], numba_type, doc: str):
    """A kernel call ``F(var)`` that is the constant ``value_of(variant)``: an intrinsic that numba evaluates
    while typing and emits as a constant (a jitted function would be typed again at every call site)."""

    @intrinsic
    def constant(typingctx, var):
        if not isinstance(var, VariantType):
            raise TypeError(f"expected a Variant, got {var}")
        value = value_of(var.variant)

        def codegen(context, builder, sig, args):
            return context.get_constant_generic(builder, numba_type, value)

        return numba_type(var), codegen

    constant.__doc__ = doc
    return constant


def stack_array(size_of: Callable[[Variant], int], doc: str):
    """A kernel call ``F(var)`` giving a pointer to a stack array of ``size_of(variant)`` float64 (at least 1),
    which LLVM promotes to registers; wrap it with ``numba.carray``."""

    @intrinsic
    def alloca(typingctx, var):
        size = max(1, int(size_of(var.variant)))

        def codegen(context, builder, sig, args):
            return cgutils.alloca_once(builder, context.get_value_type(types.float64), size=size)

        return types.CPointer(types.float64)(var), codegen

    alloca.__doc__ = doc
    return alloca
