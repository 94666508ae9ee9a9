"""The controller protocol: propose a torque, commit the torque applied, and an explicit, copyable memory.

Every controller of the project (:data:`baselines.competitors.COMPETITORS`, the ILC, the residual policy) is a
:class:`Controller`:

* ``propose(obs)`` -> the torque [N m] the controller commands for the observation (one or a batch), WITHOUT
  advancing its memory: the same observation proposed twice gives the same torque;
* ``commit(obs, tau_applied)`` advances the memory with that observation and the torque actually applied [N m]
  (after a residual, a saturation or a safety filter that sits between the two);
* ``reset(rows=None)`` restarts the memory of every row, or of ``rows`` (indices or a bool mask of the batch): their
  next observation is the first of an episode;
* ``state()`` -> a deep copy of the memory (a plain dict), ``restore(state, rows=None)`` puts it back, for every row
  or only for ``rows``.

The torque has the shape of the controller's ``torque(obs)``: a float for one observation of a one-joint controller
(the one-link arm's), ``(B,)`` for a batch of them; ``(n_joints,)`` and ``(B, n_joints)`` on an arm. The SB3 policy
interface ``predict(obs, state, episode_start, deterministic)`` is written once, here, on top of the protocol:
``episode_start`` rows are ``reset``, then ``propose``, the action ``clip(tau / max_torque, -1, 1)`` as float32, and
``commit`` of the torque that action applies.

A controller says what its memory is: :attr:`Controller.memory_fields` names its own attributes (arrays with one row
per batch row, tuples of them, lists with one entry per row, or records of these), :attr:`Controller.memory_parts`
the attributes holding objects with a memory of their own (an observer, a base controller). A memoryless controller
names none, and its ``state()`` is empty. A subclass gives ``_validated(obs) -> (batch, single)``, ``_advance(batch)
-> (tau, context)`` (the torque of a batch with the memory advanced on its observation) and ``_applied(context,
tau_applied)`` (the memory's part that needs the torque applied).
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np

__all__ = ["Controller", "Memory", "restart_rows"]


def restart_rows(rows: Any, batch: int) -> np.ndarray:
    """``rows`` (a bool per row, one bool for all, or indices) as sorted unique row indices of a batch of ``batch``."""
    arr = np.asarray(rows)
    if arr.dtype == bool:
        mask = np.broadcast_to(arr.reshape(-1), (batch,)) if arr.size == 1 else arr.reshape(-1)
        if mask.shape != (batch,):
            raise ValueError(f"rows as a mask must have one bool per row ({batch}), got shape {arr.shape}")
        return np.flatnonzero(mask)
    idx = np.unique(arr.reshape(-1).astype(np.int64))
    if idx.size and (idx[0] < 0 or idx[-1] >= batch):
        raise ValueError(f"rows must be indices in [0, {batch}), got {arr.reshape(-1).tolist()}")
    return idx


class _NoRowMemory(Exception):
    """The saved memory held no batch yet (None) where the current one does: its rows cannot be put back one by one."""


def _put_rows(current: Any, saved: Any, rows: np.ndarray, name: str) -> Any:
    """``current`` with ``rows`` taken from ``saved`` (arrays in place; a tuple field by field; a list per row)."""
    if saved is None:
        if current is None:
            return None
        raise _NoRowMemory(name)
    if isinstance(saved, np.ndarray) and isinstance(current, np.ndarray) and saved.shape == current.shape:
        current[rows] = saved[rows]
        return current
    if isinstance(saved, tuple) and isinstance(current, tuple) and len(saved) == len(current):
        return tuple(_put_rows(c, s, rows, name) for c, s in zip(current, saved, strict=True))
    if isinstance(saved, list) and isinstance(current, list) and len(saved) == len(current):
        for i in rows:
            current[i] = copy.deepcopy(saved[i])
        return current
    if hasattr(saved, "__dict__") and type(saved) is type(current):
        for k, v in vars(saved).items():
            setattr(current, k, _put_rows(getattr(current, k), v, rows, f"{name}.{k}"))
        return current
    if isinstance(saved, (int, float, str, bool, type(None))) and saved == current:
        return current
    raise ValueError(f"the memory {name!r} of the saved state and the current one are not of the same batch: "
                     "restore it for every row (rows=None)")  # fmt: skip


def _copied(value: Any) -> Any:
    """A deep copy of a memory's value (arrays and tuples of them directly, anything else by ``copy.deepcopy``)."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, np.ndarray):
        return value.copy()
    if type(value) is tuple:
        return tuple(_copied(v) for v in value)
    return copy.deepcopy(value)


class Memory:
    """An explicit memory: :meth:`state` and :meth:`restore` over :attr:`memory_fields` and :attr:`memory_parts`."""

    memory_fields: tuple[str, ...] = ()
    """The attributes that hold the memory (per batch row), deep-copied by :meth:`state`."""
    memory_parts: tuple[str, ...] = ()
    """The attributes that hold objects with a memory of their own (an observer, a base): their ``state()``."""

    def state(self) -> dict[str, Any]:
        """A deep copy of the memory: ``{field: value}`` and ``{part: part.state()}`` (None for an absent part)."""
        out = {name: _copied(getattr(self, name)) for name in self.memory_fields}
        for name in self.memory_parts:
            part = getattr(self, name)
            out[name] = None if part is None else part.state()
        return out

    def restore(self, state: dict[str, Any], rows: Any = None) -> bool:
        """Put a :meth:`state` back: for every row (``rows=None``), or for ``rows`` only (indices or a bool mask;
        the current memory must hold the same batch then). Returns False if some memory held no batch yet in
        ``state`` (it began after it), so that these rows could not be put back: a :class:`Controller` then
        restarts them at their next observation, which is where a row without memory starts."""
        return self._put(state, rows, True)

    def _put(self, state: dict[str, Any], rows: Any, copy_values: bool) -> bool:
        """:meth:`restore`; ``copy_values=False`` takes the state's values themselves (a state no one else holds)."""
        complete = True
        if not isinstance(state, dict) or set(state) != set(self.memory_fields) | set(self.memory_parts):
            raise ValueError(f"not a state of {type(self).__name__}: it needs the keys "
                             f"{sorted(set(self.memory_fields) | set(self.memory_parts))}")  # fmt: skip
        for name in self.memory_fields:
            if rows is None:
                setattr(self, name, _copied(state[name]) if copy_values else state[name])
            else:
                try:
                    setattr(self, name, _put_rows(getattr(self, name), state[name], self._rows_of(rows, name), name))
                except _NoRowMemory:
                    complete = False
        for name in self.memory_parts:
            part = getattr(self, name)
            if part is not None and state[name] is not None:
                complete &= part._put(state[name], rows, copy_values) is not False
        return complete

    def _rows_of(self, rows: Any, name: str) -> np.ndarray:
        value = getattr(self, name)
        while isinstance(value, tuple) and value:
            value = value[0]
        if isinstance(value, np.ndarray) and value.ndim:
            return restart_rows(rows, value.shape[0])
        return np.asarray(rows).reshape(-1) if np.asarray(rows).dtype != bool else np.flatnonzero(rows)


class Controller(Memory):
    """The protocol (module docstring): ``propose``, ``commit``, ``reset``, ``state``/``restore`` and SB3's
    ``predict`` on top of them. ``max_torque`` [N m] (a float, or one per joint) and ``joint_arrays`` (the torque
    per joint in a last axis) come from the subclass."""

    joint_arrays = False
    _proposal: tuple[np.ndarray, dict[str, Any], Any] | None = None
    _restart: np.ndarray | None = None  # rows to restart at the next observation (indices), None: none

    # ------------------------------------------------------------------ what a subclass gives
    def _validated(self, obs: Any) -> tuple[np.ndarray, bool]:
        raise NotImplementedError

    def _advance(self, batch: np.ndarray) -> tuple[np.ndarray, Any]:
        raise NotImplementedError

    def _applied(self, context: Any, tau_applied: np.ndarray) -> None:
        pass

    def _clear_memory(self) -> None:
        """Forget the whole memory (``reset()``): a subclass clears its fields and its parts."""

    def _invalidate(self) -> None:
        """Drop what is cached from the memory (on :meth:`restore`): a subclass's caches."""

    # ------------------------------------------------------------------ the protocol
    def take_restarts(self, batch: int) -> np.ndarray | None:
        """The rows to restart on this batch's observation (a bool per row), None if none; consumes them."""
        restart, self._restart = self._restart, None
        if restart is None or not restart.size:
            return None
        if restart[-1] >= batch:
            raise ValueError(f"reset(rows) named row {int(restart[-1])}, the observation has {batch} rows")
        start = np.zeros(batch, dtype=bool)
        start[restart] = True
        return start

    def reset(self, rows: Any = None) -> None:
        """Restart the memory of every row (``rows=None``: a new batch), or of ``rows`` (indices, or a bool mask):
        their next observation starts an episode."""
        self._proposal = None
        if rows is None:
            self._restart = None
            self._clear_memory()
            return
        arr = np.asarray(rows)
        idx = np.flatnonzero(arr.reshape(-1)) if arr.dtype == bool else np.asarray(arr, dtype=np.int64).reshape(-1)
        if idx.size and idx.min() < 0:
            raise ValueError(f"rows must be indices >= 0 or a bool mask, got {arr.tolist()}")
        self._restart = np.union1d(idx, self._restart if self._restart is not None else np.zeros(0, np.int64))

    def state(self) -> dict[str, Any]:
        out = super().state()
        out["_restart"] = None if self._restart is None else self._restart.copy()
        return out

    def _put(self, state: dict[str, Any], rows: Any, copy_values: bool) -> bool:
        self._proposal = None
        self._invalidate()
        if not isinstance(state, dict) or "_restart" not in state:
            raise ValueError(f"not a state of {type(self).__name__}: it has no pending restarts ('_restart')")
        state = dict(state)
        saved = state.pop("_restart")
        complete = super()._put(state, rows, copy_values)
        if rows is None:
            self._restart = None if saved is None else saved.copy()
            return True
        arr = np.asarray(rows)
        idx = np.flatnonzero(arr.reshape(-1)) if arr.dtype == bool else arr.reshape(-1).astype(np.int64)
        now = np.zeros(0, np.int64) if self._restart is None else np.setdiff1d(self._restart, idx)
        back = np.zeros(0, np.int64) if saved is None else np.intersect1d(saved, idx)
        merged = np.union1d(now, back).astype(np.int64)
        self._restart = merged if merged.size else None
        if not complete:  # these rows had no memory in the state: they start afresh, as a new row does
            self.reset(idx)
        return True

    def _tau_out(self, tau: np.ndarray, single: bool) -> Any:
        if not single:
            return tau
        return tau[0] if self.joint_arrays else float(tau[0])

    def _tau_batch(self, tau: Any, rows: int) -> np.ndarray:
        shape = (rows, self.n_joints) if self.joint_arrays else (rows,)
        arr = np.asarray(tau, dtype=np.float64)
        size = rows * self.n_joints if self.joint_arrays else rows
        if arr.size != size or not np.isfinite(arr).all():
            raise ValueError(f"tau_applied must be {size} finite torque(s) [N m], got {arr.shape}")
        return arr.reshape(shape)

    def check(self, obs: Any) -> tuple[np.ndarray, bool]:
        """``obs`` checked as the controller checks it (shape, real, finite; a glitch beyond ten times a channel's
        range saturated there), as a batch, and whether it was one observation; a ValueError or TypeError names what
        is wrong, before anything is updated."""
        return self._validated(obs)

    def proposed_state(self) -> dict[str, Any]:
        """A copy of the memory as the last proposal leaves it for its commit (its observation folded in, before the
        torque applied: an observer's estimate of it), or of the current memory if no proposal is pending."""
        return self.state() if self._proposal is None else copy.deepcopy(self._proposal[1])

    def propose(self, obs: Any) -> Any:
        """The torque [N m] commanded for ``obs`` (module docstring for its shape); the memory does not advance."""
        batch, single = self._validated(obs)
        return self._tau_out(self._propose(batch), single)

    def commit(self, obs: Any, tau_applied: Any) -> None:
        """Advance the memory on ``obs`` with the torque applied for it [N m] (the shape of :meth:`propose`'s);
        ``obs=None``: on the observation of the last :meth:`propose` (which must be pending)."""
        if obs is None:
            if self._proposal is None:
                raise ValueError("commit(None, tau) commits the last proposal, and none is pending: propose first")
            batch = self._proposal[0]
        else:
            batch, _ = self._validated(obs)
        self._commit(batch, self._tau_batch(tau_applied, batch.shape[0]))

    def _propose(self, batch: np.ndarray) -> np.ndarray:
        saved = self.state()
        tau, context = self._advance(batch)
        after = self.state()
        self._put(saved, None, False)  # both states are this call's own copies: taken, not copied again
        self._proposal = (batch.copy(), after, context)
        return tau

    def _commit(self, batch: np.ndarray, tau: np.ndarray) -> None:
        p = self._proposal
        if p is not None and (p[0] is batch or p[0].shape == batch.shape and np.array_equal(p[0], batch)):
            self._put(p[1], None, False)
            context = p[2]
        else:
            context = self._advance(batch)[1]
        self._proposal = None
        self._applied(context, tau)

    def action(self, tau: Any) -> np.ndarray:
        """The env action of a batch of torques (B,) or (B, n_joints): ``clip(tau / max_torque, -1, 1)``, float32
        (B, n_joints)."""
        action = np.clip(np.asarray(tau) / self.max_torque, -1.0, 1.0).astype(np.float32)
        return action if self.joint_arrays else action.reshape(-1, 1)

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, Any]:  # fmt: skip
        """The SB3 policy interface on the protocol: ``episode_start`` (one bool, or one per row) resets those rows,
        then the action of :meth:`propose` (float32, (n_joints,) or (B, n_joints); (1,) or (B, 1) for one joint) and
        :meth:`commit` of the torque it applies. ``state`` is returned unchanged, ``deterministic`` is ignored."""
        batch, single = self._validated(observation)
        if episode_start is not None:
            start = restart_rows(np.asarray(episode_start, dtype=bool), batch.shape[0])
            if start.size:
                self.reset(start)
        self._proposal = None  # propose then commit of the same batch: the memory advanced in place, once
        tau, context = self._advance(batch)
        action = self.action(tau)
        applied = action.astype(np.float64) * self.max_torque
        self._applied(context, applied if self.joint_arrays else applied[:, 0])
        return (action[0] if single else action), state
