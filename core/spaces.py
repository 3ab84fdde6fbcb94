"""Declared state spaces: per-dimension kind and resolution, plus a discrete action set.

Plain dataclasses (no pydantic in core). ``StateSpace`` also knows how to turn raw
states into the real-valued features PCD models:

- continuous: the value itself, resolution eps;
- circular (radians): (cos, sin) on the unit circle, resolution eps in both (an
  arc of eps radians is a chord of about eps); a change is the wrapped difference
  in (-pi, pi];
- categorical (integer codes 0..n-1): one indicator feature per category,
  resolution eps (default 0.1, so mixing categories in one Gaussian piece is
  expensive). PCD has no categorical model yet; indicator axes keep a single code
  path and scale with many categorical sensors (grouping by the tuple of
  categories would not).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Dimension", "StateSpace", "DIMENSION_KINDS"]

DIMENSION_KINDS = ("continuous", "circular", "categorical")


@dataclass(frozen=True)
class Dimension:
    """One state dimension: ``name``, ``kind``, ``resolution`` (eps, > 0), ``n_categories``."""

    name: str
    kind: str = "continuous"
    resolution: float = 1.0
    n_categories: int | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"dimension name must be a non-empty string, got {self.name!r}")
        if self.kind not in DIMENSION_KINDS:
            raise ValueError(f"dimension {self.name!r}: kind must be one of {DIMENSION_KINDS}, got {self.kind!r}")
        res = float(self.resolution)
        if not math.isfinite(res) or res <= 0:
            raise ValueError(f"dimension {self.name!r}: resolution must be finite and > 0, got {self.resolution!r}")
        object.__setattr__(self, "resolution", res)
        if self.kind == "categorical":
            if self.n_categories is None or int(self.n_categories) != self.n_categories or self.n_categories < 2:
                raise ValueError(f"dimension {self.name!r}: categorical needs n_categories >= 2, got {self.n_categories!r}")
            object.__setattr__(self, "n_categories", int(self.n_categories))
        elif self.n_categories is not None:
            raise ValueError(f"dimension {self.name!r}: n_categories is only for categorical dimensions")

    @property
    def n_features(self) -> int:
        """Number of real features this dimension becomes."""
        return {"continuous": 1, "circular": 2, "categorical": self.n_categories or 0}[self.kind]

    def to_dict(self) -> dict:
        return {"name": self.name, "kind": self.kind, "resolution": self.resolution,
                "n_categories": self.n_categories}

    @classmethod
    def from_dict(cls, data: dict) -> "Dimension":
        try:
            return cls(name=data["name"], kind=data.get("kind", "continuous"),
                       resolution=data.get("resolution", 1.0), n_categories=data.get("n_categories"))
        except (KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f"invalid dimension description {data!r}: {exc!r}") from exc


@dataclass(frozen=True)
class StateSpace:
    """The declared state space (``dims``) and discrete action set (``actions``, names)."""

    dims: tuple = field(default_factory=tuple)
    actions: tuple = field(default_factory=tuple)

    def __post_init__(self):
        dims = tuple(self.dims)
        actions = tuple(self.actions)
        if not dims:
            raise ValueError("a state space needs at least one dimension")
        for d in dims:
            if not isinstance(d, Dimension):
                raise ValueError(f"dims must be Dimension objects, got {type(d).__name__}")
        names = [d.name for d in dims]
        if len(set(names)) != len(names):
            raise ValueError(f"dimension names must be unique, got {names}")
        if not actions:
            raise ValueError("a state space needs at least one action")
        if not all(isinstance(a, str) and a for a in actions):
            raise ValueError(f"action names must be non-empty strings, got {actions!r}")
        if len(set(actions)) != len(actions):
            raise ValueError(f"action names must be unique, got {actions!r}")
        object.__setattr__(self, "dims", dims)
        object.__setattr__(self, "actions", actions)

    # ------------------------------------------------------------ basics
    @property
    def n_dims(self) -> int:
        return len(self.dims)

    @property
    def n_actions(self) -> int:
        return len(self.actions)

    @property
    def n_features(self) -> int:
        return sum(d.n_features for d in self.dims)

    @property
    def feature_resolution(self) -> np.ndarray:
        """eps of each feature of ``features(states)``."""
        return np.concatenate([np.full(d.n_features, d.resolution) for d in self.dims])

    @property
    def change_dims(self) -> np.ndarray:
        """Indices of the dimensions whose change s' - s is modelled (continuous, circular)."""
        return np.array([i for i, d in enumerate(self.dims) if d.kind != "categorical"], dtype=np.int64)

    @property
    def categorical_dims(self) -> np.ndarray:
        return np.array([i for i, d in enumerate(self.dims) if d.kind == "categorical"], dtype=np.int64)

    def action_index(self, actions) -> np.ndarray:
        """Action ids (n,) from ids or names; ValueError for unknown actions."""
        arr = np.asarray(actions)
        if arr.ndim != 1:
            raise ValueError(f"actions must be one-dimensional, got shape {arr.shape}")
        if arr.dtype.kind in "US":
            lookup = {name: i for i, name in enumerate(self.actions)}
            unknown = sorted({str(a) for a in arr.tolist() if a not in lookup})
            if unknown:
                raise ValueError(f"unknown action name(s) {unknown}; known: {list(self.actions)}")
            return np.array([lookup[a] for a in arr.tolist()], dtype=np.int64)
        if arr.dtype.kind == "b" or arr.dtype.kind not in "iuf":
            raise ValueError(f"actions must be integer ids or action names, got dtype {arr.dtype}")
        if arr.dtype.kind == "f":
            if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
                raise ValueError("actions must be integer ids (got non-integral or non-finite values)")
        ids = arr.astype(np.int64)
        bad = (ids < 0) | (ids >= self.n_actions)
        if np.any(bad):
            raise ValueError(f"unknown action id {int(ids[np.argmax(bad)])} at index {int(np.argmax(bad))}; "
                             f"valid ids are 0..{self.n_actions - 1}")
        return ids

    def validate_states(self, states, name: str = "states") -> np.ndarray:
        """(n, n_dims) float64 array, finite, categorical codes valid; else ValueError."""
        try:
            arr = np.asarray(states, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name} must be numeric: {exc}") from exc
        if arr.ndim != 2 or arr.shape[1] != self.n_dims:
            raise ValueError(f"{name} must have shape (n, {self.n_dims}) for dims "
                             f"{[d.name for d in self.dims]}, got {arr.shape}")
        finite = np.isfinite(arr)
        if not finite.all():
            row, col = np.argwhere(~finite)[0]
            raise ValueError(f"{name} has a non-finite value at row {row}, dimension {self.dims[col].name!r}")
        for i in self.categorical_dims:
            col = arr[:, i]
            n_cat = self.dims[i].n_categories
            bad = (col != np.round(col)) | (col < 0) | (col >= n_cat)
            if np.any(bad):
                row = int(np.argmax(bad))
                raise ValueError(f"{name}: dimension {self.dims[i].name!r} is categorical with codes "
                                 f"0..{n_cat - 1}, got {col[row]!r} at row {row}")
        return arr

    # ---------------------------------------------------------- features
    def features(self, states: np.ndarray) -> np.ndarray:
        """Real features (n, n_features) of validated states."""
        n = states.shape[0]
        out = np.empty((n, self.n_features))
        j = 0
        for i, d in enumerate(self.dims):
            col = states[:, i]
            if d.kind == "continuous":
                out[:, j] = col
            elif d.kind == "circular":
                out[:, j] = np.cos(col)
                out[:, j + 1] = np.sin(col)
            else:
                block = out[:, j:j + d.n_categories]
                block[:] = 0.0
                block[np.arange(n), col.astype(np.int64)] = 1.0
            j += d.n_features
        return out

    def changes(self, states: np.ndarray, next_states: np.ndarray) -> np.ndarray:
        """s' - s for the continuous and circular dimensions (circular wrapped to (-pi, pi])."""
        idx = self.change_dims
        delta = next_states[:, idx] - states[:, idx]
        for k, i in enumerate(idx):
            if self.dims[i].kind == "circular":
                delta[:, k] = np.pi - np.mod(np.pi - delta[:, k], 2 * np.pi)
        return delta

    def states_from_features(self, features: np.ndarray) -> np.ndarray:
        """Representative states (n, n_dims) of feature vectors (e.g. weighted means):
        circular angle by atan2, categorical by the largest indicator."""
        n = features.shape[0]
        out = np.empty((n, self.n_dims))
        j = 0
        for i, d in enumerate(self.dims):
            if d.kind == "continuous":
                out[:, i] = features[:, j]
            elif d.kind == "circular":
                out[:, i] = np.arctan2(features[:, j + 1], features[:, j])
            else:
                out[:, i] = np.argmax(features[:, j:j + d.n_categories], axis=1)
            j += d.n_features
        return out

    # ------------------------------------------------------------ dicts
    def to_dict(self) -> dict:
        return {"dims": [d.to_dict() for d in self.dims], "actions": list(self.actions)}

    @classmethod
    def from_dict(cls, data: dict) -> "StateSpace":
        try:
            dims = [Dimension.from_dict(d) for d in data["dims"]]
            actions = [str(a) for a in data["actions"]]
        except (KeyError, TypeError) as exc:
            raise ValueError(f"invalid state space description: {exc!r}") from exc
        return cls(dims=tuple(dims), actions=tuple(actions))
