"""The state of live Python objects as plain data, and back onto fresh objects of the same code: nothing unpickled.

:func:`capture` walks an object graph (an SB3 model with its replay buffer and its vectorised envs, mid-episode) and
returns a JSON-able tree plus a dict of numpy arrays. It descends into the instances of the project's own classes and
of Gymnasium and Stable-Baselines3 (their ``__dict__``), into lists, tuples, deques and dicts, and records numbers,
strings, None, numpy arrays and scalars, and numpy generators (their bit generator's state). Everything else
(functions, classes, modules, enums, torch modules, compiled kernels, file handles, environment specs) is marked
``skip``: it is code or configuration, rebuilt from the run's config rather than saved.

:func:`restore` walks a *fresh* graph built by the same code from the same config (the envs constructed and reset,
the model constructed) together with a tree, and writes the saved values into it: arrays in place (so views and
shared buffers stay shared), numbers and strings by assignment, generator states by ``bit_generator.state``. The
tree can name no class and no function: the class of every object is the fresh object's own, and a saved object
with no fresh counterpart is an error (:class:`StateMismatch`), never something built from the file. The file can
therefore set data, not run code. A tree that does not fit the fresh graph (other code, another config) is
refused with the first path where they differ.
"""

from __future__ import annotations

import collections
import enum
import logging
import types
from typing import Any

import numpy as np

__all__ = ["StateMismatch", "capture", "restore"]

log = logging.getLogger(__name__)

# instances of classes from these top-level packages are walked into; any other object is skipped
WALKED_PACKAGES = ("flexarm_env", "agents", "baselines", "flexarm", "gymnasium", "stable_baselines3")
# ... except these, which are configuration or I/O (an env spec holds an entry point: code by name)
SKIPPED_CLASSES = (
    "gymnasium.envs.registration.EnvSpec",
    "stable_baselines3.common.logger.Logger",
)
_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "MT19937", "Philox", "SFC64")
_SCALARS = (type(None), bool, int, float, str)
_CODE = (types.FunctionType, types.BuiltinFunctionType, types.MethodType, types.ModuleType, type)


class StateMismatch(ValueError):
    """A saved state that does not fit the fresh objects (another version of the code, or another config)."""


def _class_name(obj: Any) -> str:
    t = type(obj)
    return f"{t.__module__}.{t.__qualname__}"


def _same(a: Any, b: Any) -> bool:
    return a is b or (type(a) is type(b) and isinstance(a, _SCALARS) and a == b)


def _walked(obj: Any) -> bool:
    t = type(obj)
    return (
        hasattr(obj, "__dict__")
        and not isinstance(obj, enum.Enum)
        and not any(f"{c.__module__}.{c.__qualname__}" == "torch.nn.modules.module.Module" for c in t.__mro__)
        and t.__module__.split(".")[0] in WALKED_PACKAGES
        and _class_name(obj) not in SKIPPED_CLASSES
        and not isinstance(obj, _CODE)
    )


# --------------------------------------------------------------------------- capture
class _Capture:
    def __init__(self) -> None:
        self.arrays: dict[str, np.ndarray] = {}
        self.memo: dict[int, int] = {}  # id(obj) -> node id
        self._keep: list[Any] = []  # the walked objects stay alive, so that their ids stay unique

    def node(self, obj: Any) -> Any:
        if isinstance(obj, _SCALARS):
            return obj
        if id(obj) in self.memo:
            return {"t": "ref", "p": self.memo[id(obj)]}
        n = self.memo[id(obj)] = len(self.memo)
        self._keep.append(obj)
        out = self._node(obj)
        out["id"] = n
        return out

    def _array(self, value: np.ndarray) -> str:
        key = f"a{len(self.arrays)}"
        self.arrays[key] = value
        return key

    def _node(self, obj: Any) -> dict[str, Any]:
        if isinstance(obj, np.ndarray):
            if obj.dtype.hasobject:
                return {"t": "skip"}
            return {"t": "nd", "k": self._array(obj)}
        if isinstance(obj, np.generic):
            return {"t": "np", "k": self._array(np.asarray(obj))}
        if isinstance(obj, np.random.Generator):
            bg = obj.bit_generator
            return {"t": "gen", "bg": type(bg).__name__, "v": self.node(bg.state)}
        if isinstance(obj, collections.deque):
            return {"t": "deque", "maxlen": obj.maxlen, "v": [self.node(x) for x in obj]}
        if isinstance(obj, (list, tuple)):
            return {"t": "list" if isinstance(obj, list) else "tuple", "v": [self.node(x) for x in obj]}
        if isinstance(obj, dict):
            if not all(isinstance(k, _SCALARS) for k in obj):
                return {"t": "skip"}
            return {"t": "dict", "v": [[k, self.node(v)] for k, v in obj.items()]}
        if _walked(obj):
            return {"t": "obj", "cls": _class_name(obj), "v": {k: self.node(v) for k, v in vars(obj).items()}}
        log.debug("state_tree: not saved (rebuilt from the config): %s", _class_name(obj))
        return {"t": "skip"}


def capture(root: Any) -> tuple[Any, dict[str, np.ndarray]]:
    """``(tree, arrays)``: the state of ``root`` as JSON-able data and the numpy arrays it refers to by key."""
    c = _Capture()
    return c.node(root), c.arrays


# --------------------------------------------------------------------------- restore
_MISSING = object()


class _Restore:
    def __init__(self, arrays: Any) -> None:
        self.arrays = arrays
        self.done: dict[int, Any] = {}  # node id -> the restored object
        self.skipped: set[Any] = set()  # node ids of skipped objects: a reference to one keeps the fresh value

    def array(self, key: str, path: str) -> np.ndarray:
        if key not in self.arrays:
            raise StateMismatch(f"{path}: array {key!r} is missing from the checkpoint")
        return self.arrays[key]

    def value(self, fresh: Any, node: Any, path: str) -> Any:
        """The restored value for the place that holds ``fresh`` (``fresh`` itself, updated, where possible)."""
        if not isinstance(node, dict):
            if not isinstance(node, _SCALARS) or isinstance(node, (list, dict)):
                raise StateMismatch(f"{path}: not a state value ({type(node).__name__})")
            return node
        kind = node.get("t")
        if kind == "ref":
            if node.get("p") in self.skipped:
                return fresh
            if node.get("p") not in self.done:
                raise StateMismatch(f"{path}: a reference to an object not restored before it")
            return self.done[node["p"]]
        if kind == "skip":
            self.skipped.add(node.get("id"))
            return fresh
        handler = getattr(self, f"_{kind}", None)
        if handler is None:
            raise StateMismatch(f"{path}: unknown state node {kind!r}")
        out = handler(fresh, node, path)
        self.done[node.get("id")] = out
        return out

    def _early(self, node: dict[str, Any], target: Any) -> None:
        """Register ``target`` before its children are restored (a child may refer back to it: a cycle)."""
        self.done[node.get("id")] = target

    def _nd(self, fresh: Any, node: dict[str, Any], path: str) -> np.ndarray:
        saved = self.array(node["k"], path)
        if (isinstance(fresh, np.ndarray) and fresh.shape == saved.shape and fresh.dtype == saved.dtype
                and fresh.flags.writeable):  # fmt: skip
            fresh[...] = saved
            return fresh
        return np.array(saved)

    def _np(self, fresh: Any, node: dict[str, Any], path: str) -> Any:
        return self.array(node["k"], path)[()]

    def _gen(self, fresh: Any, node: dict[str, Any], path: str) -> np.random.Generator:
        name = node.get("bg")
        if name not in _BIT_GENERATORS:
            raise StateMismatch(f"{path}: unknown bit generator {name!r}")
        if not (isinstance(fresh, np.random.Generator) and type(fresh.bit_generator).__name__ == name):
            fresh = np.random.Generator(getattr(np.random, name)())
        state = self.value(None, node["v"], f"{path}.state")
        try:
            fresh.bit_generator.state = state
        except (TypeError, ValueError, KeyError) as exc:
            raise StateMismatch(f"{path}: not a {name} state ({exc})") from None
        return fresh

    def _sequence(self, fresh: Any, items: list[Any], path: str) -> list[Any]:
        same = isinstance(fresh, (list, tuple, collections.deque)) and len(fresh) == len(items)
        olds = list(fresh) if same else [_MISSING] * len(items)
        return [self.value(None if o is _MISSING else o, n, f"{path}[{i}]") for i, (o, n) in
                enumerate(zip(olds, items, strict=True))]  # fmt: skip

    def _list(self, fresh: Any, node: dict[str, Any], path: str) -> list[Any]:
        if isinstance(fresh, list):
            self._early(node, fresh)
        values = self._sequence(fresh, node["v"], path)
        if isinstance(fresh, list):
            fresh[:] = values
            return fresh
        return values

    def _tuple(self, fresh: Any, node: dict[str, Any], path: str) -> tuple[Any, ...]:
        values = self._sequence(fresh, node["v"], path)
        if isinstance(fresh, tuple) and len(fresh) == len(values) and all(map(_same, fresh, values)):
            return fresh
        if isinstance(fresh, tuple) and type(fresh) is not tuple and hasattr(fresh, "_fields"):
            return type(fresh)(*values)  # a named tuple of the fresh object's own type
        return tuple(values)

    def _deque(self, fresh: Any, node: dict[str, Any], path: str) -> collections.deque:
        values = self._sequence(fresh, node["v"], path)
        if isinstance(fresh, collections.deque) and fresh.maxlen == node.get("maxlen"):
            fresh.clear()
            fresh.extend(values)
            return fresh
        return collections.deque(values, maxlen=node.get("maxlen"))

    def _dict(self, fresh: Any, node: dict[str, Any], path: str) -> dict[Any, Any]:
        target = fresh if isinstance(fresh, dict) else {}
        self._early(node, target)
        keys = []
        for key, sub in node["v"]:
            if not isinstance(key, _SCALARS) or isinstance(key, float):
                raise StateMismatch(f"{path}: a dict key that is not a name ({key!r})")
            keys.append(key)
            target[key] = self.value(target.get(key), sub, f"{path}[{key!r}]")
        for extra in [k for k in target if k not in keys]:
            del target[extra]
        return target

    def _obj(self, fresh: Any, node: dict[str, Any], path: str) -> Any:
        if fresh is None or not _walked(fresh) or _class_name(fresh) != node.get("cls"):
            got = "nothing" if fresh is None else _class_name(fresh)
            raise StateMismatch(f"{path}: the checkpoint holds a {node.get('cls')}, this code has {got}")
        self._early(node, fresh)
        attrs = vars(fresh)
        for name, sub in node["v"].items():
            old = attrs.get(name, _MISSING)
            new = self.value(None if old is _MISSING else old, sub, f"{path}.{name}")
            if new is not old:
                attrs[name] = new
        return fresh


def restore(fresh: Any, tree: Any, arrays: Any) -> Any:
    """Write the state ``(tree, arrays)`` of :func:`capture` into ``fresh`` (see the module docstring); returns
    ``fresh`` (or, for a root that is a plain value, the value). :class:`StateMismatch` if they do not fit."""
    return _Restore(arrays).value(fresh, tree, "state")
