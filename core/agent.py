"""ClassAgent: contexts learned from transitions, model-based planning with optimism where unsure.

What it learns (../shared/design/learning.md), with no cell size or layout given:

* Contexts. The transitions z = [s' - s, r, done] of every action are decomposed by one
  description-length regression tree over the state s (``ContextTree``): a leaf is a context,
  a region where each action has one consistent outcome, modelled per action by a Gaussian around
  a local linear model of z given s (or a constant, whichever codes shorter). A cut is made where it
  saves bits (Gaussian code length in units of the resolution epsilon, half log2 n bits per
  parameter, the bits naming the cut) and at least ``min_gain`` bits per point of its smaller side,
  so contexts are many where outcomes change (in front of a wall, "east" stops moving the point)
  and few where nothing happens. The actions share their cuts: per-action partitions gave
  products of unaligned cuts (measured on the U-maze: 241 per-action contexts, 2,676 distinct
  signatures), so here a context is its own signature. Cuts use the state's *slow* dims only (where
  the robot is, found from the data: mean |s' - s| over spread), and only the change of those dims,
  the reward and the end decide them; fast dims (velocities) are modelled inside each context.
  Why not PCD over [s, s' - s, r] (classmap.core.ContextMap): the agent refits every few dozen
  steps (ContextMap.refit took 4.5 s on 2,000 transitions here), needs the context of a state
  with no outcome yet (a lookup by s alone) and a vectorised local model per (context, action).
* Acting. Value iteration over representative states (kept next states, one per cell of half a
  typical step): each (state, action) leads to the representative nearest its predicted next
  state. The prediction is the mean of the action's real outcomes within a typical step of the
  state where there are at least ``known_after`` of them, else the context's local linear model
  (one try of "east" in a context says what "east" does near its tries in it). Optimism: a pair is
  worth ``optimism`` x r_max when its prediction is unsure (no real outcomes near, and the action
  untried in the context, or the prediction leaving the states seen so far by more than ``novelty``
  typical steps, or no try of the action within ``support`` typical steps), so exploring is itself
  planned; with a support radius the greedy plan gives unsure pairs no value. In reward mode, once a
  reward was seen, the agent follows the greedy plan wherever it knows a way to the reward, and the
  optimistic one elsewhere. ``mode="explore"``
  (goal-less) ignores rewards: each pair is worth a bonus that falls with how often its predicted
  next state was visited (``explore_bonus``; off: only the unsure pairs have value). Ties keep the previous action
  (with momentum one press from rest barely moves). ``act(obs, greedy=True)``: no optimism, and a
  plan of its own (``greedy_reward``: a reward seen in one try counts less than one seen in every try;
  ``greedy_fallback``: where it knows no way, the contexts' models trusted away from their tries).
  Rewards and ends are predicted from real outcomes, and from a context's model only within
  ``novelty`` typical steps of a real one (``reward_model``): a goal is a point event, which a
  context's model would spread over the whole context. A pair that leads back to its own
  representative is worth its reward alone (``stay_pays`` off): a reward that comes some of the
  times (a goal that moves between episodes) does not pay again by waiting. An outcome a typical
  step away from what the plan expected rebuilds the plan within ``surprise_replan_every``
  transitions (``surprise``). Within an episode, training expects no reward where a step of that episode
  arrived without one (``episode_memory``): a goal that moves between episodes is not where this one passed; the
greedy policy, told its own steps (``observe_greedy``), keeps the same memory of its episode (``greedy_memory``).

The contexts are refitted from all kept transitions when 10% more arrived (geometric schedule);
the planner is rebuilt every ``replan_every`` (10) transitions, warm-started. Numpy + scipy; no I/O.

    agent = ClassAgent(env.observation_space, env.action_space, seed=0)
    a = agent.act(obs)                      # int (or an array of ints for a batch of states)
    agent.observe(obs, a, reward, next_obs, terminated, truncated)
    agent.n_contexts, agent.expected_change(obs, a), agent.tries(obs)
    blob = agent.snapshot(); same = ClassAgent.restore(blob)

``ClassPolicy`` wraps it in the policy service's shape (act(states, mode), observe(states, actions,
next_states, rewards, done), set_map, replan, state_bytes / load_state).
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import threading

import numpy as np

SNAPSHOT_FORMAT = "classmap-class-agent/1"

#: ClassAgent settings for a wheeled robot whose observation starts with its pose x, y, cos, sin of the
#: heading (classmap's ColorMaze envs): model the pose only (not the ray readings, not the echo of the
#: last command), cut along all of it (a turn moves no x, y, so the heading must be in the contexts),
#: measure the planner's distances in each dim's typical move (a 45 degree turn and a step forward count
#: alike), and keep at most 64 contexts. Novelty 1 and no support radius: the frontier and trust rules
#: measured on this robot (novelty 2, tuned on PointMaze, left seed 0 of the coloured U-maze without
#: a reward in 3M env steps). Ties keep the previous action without preferring moving ones (that
#: preference took 1.62M / 1.79M env steps instead of 1.24M / 1.27M on seeds 0 / 4 of the coloured U-maze).
#: cut_ties "gap": the ties of the tree it was measured with.
ROBOT_POSE_SETTINGS = {"state_dims": [0, 1, 2, 3], "cut_dims": "all", "planner_metric": "step", "max_contexts": 64,
                       "novelty": 1.0, "support": 0.0, "prefer_moving": False, "reward_model": "context",
                       "stay_pays": True, "surprise": 0.0, "reward_prior": 0.0,
                       "greedy_reward": "plan", "greedy_fallback": False, "cut_ties": "gap", "explore_bonus": False,
                       "exploit_warm": True, "reward_bonus": False, "successors": 1, "episode_memory": 0.0, "greedy_memory": 0.0,
                       "replan_every": 25}
POSE_DIM_NAMES = ("x", "y", "cos_theta", "sin_theta")


def settings_for_dims(names) -> dict:
    """ClassAgent settings a declared state space calls for: ROBOT_POSE_SETTINGS where the dims start
    with the robot's pose (POSE_DIM_NAMES, as classmap's ColorMaze envs declare them), else none."""
    return dict(ROBOT_POSE_SETTINGS) if tuple(names)[:len(POSE_DIM_NAMES)] == POSE_DIM_NAMES else {}


def params_from_strings(items) -> dict:
    """Keyword arguments from command-line "NAME=VALUE" strings (VALUE read as JSON, else kept as text),
    e.g. ["known_after=2", 'cut_dims="all"', "state_dims=[0,1,2,3]"]; ValueError for an item without "="."""
    params = {}
    for item in items:
        key, sep, value = str(item).partition("=")
        if not sep or not key.isidentifier():
            raise ValueError(f"expected NAME=VALUE, got {item!r}")
        try:
            params[key] = json.loads(value)
        except json.JSONDecodeError:
            params[key] = value
    return params


_LOG2_2PIE = math.log2(2 * math.pi * math.e)
_MAX_LINEAR_Q = 12  # above this many state dims (+1), leaves are constant (prefix sums of q x q blocks)


def _finite_box(space) -> tuple[np.ndarray, np.ndarray, int]:
    shape = getattr(space, "shape", None)
    if shape is None or len(shape) != 1 or shape[0] < 1:
        raise ValueError(f"observation_space must be a flat Box (d,), got {space!r}")
    lo = np.asarray(space.low, np.float64).reshape(-1)
    hi = np.asarray(space.high, np.float64).reshape(-1)
    return lo, hi, int(shape[0])


def default_resolution(observation_space) -> np.ndarray:
    """Per-dim epsilon: (high - low) / 1000 where the space is bounded, else 0.01 (describe_space's rule)."""
    lo, hi, d = _finite_box(observation_space)
    eps = np.full(d, 0.01)
    bounded = np.isfinite(lo) & np.isfinite(hi) & (hi > lo)
    eps[bounded] = (hi[bounded] - lo[bounded]) / 1000.0
    return eps


# ---------------------------------------------------------------------------------------------
class ContextTree:
    """Shared-cut DL regression tree of every action's outcomes Z (epsilon units) over states X.

    A cut is made where it shortens the code of all actions' outcomes together, so the actions
    share their boundaries and a leaf is a signature directly (no slivers from products of
    unaligned per-action cuts). Per leaf and action, the outcome model is linear in [X, 1] or a
    constant, whichever codes shorter. Nodes are arrays (feature, threshold, left, right, leaf).
    """

    CUT_RULES = ("subtree", "each")
    TIES = ("bins", "gap")

    def __init__(self, n_actions: int, min_leaf: int = 10, max_leaves: int = 64, max_cuts: int = 48,
                 ridge: float = 1e-3, min_gain: float = 1.0, cut_rule: str = "subtree", ties: str = "gap"):
        if cut_rule not in self.CUT_RULES:
            raise ValueError(f"cut_rule must be one of {self.CUT_RULES}, got {cut_rule!r}")
        if ties not in self.TIES:
            raise ValueError(f"ties must be one of {self.TIES}, got {ties!r}")
        self.cut_rule = cut_rule
        self.ties = ties
        self.n_actions = int(n_actions)
        self.min_gain = float(min_gain)
        self.min_leaf = int(min_leaf)
        self.max_leaves = int(max_leaves)
        self.max_cuts = int(max_cuts)
        self.ridge = float(ridge)
        self.feature = np.full(1, -1, np.int64)
        self.threshold = np.zeros(1)
        self.left = np.full(1, -1, np.int64)
        self.right = np.full(1, -1, np.int64)
        self.leaf = np.zeros(1, np.int64)
        self.coef = np.zeros((1, self.n_actions, 1, 1))  # (L, A, q, dz): outcome model per leaf and action
        self.leaf_n = np.zeros((1, self.n_actions))
        self.center = np.zeros(1)
        self.scale = np.ones(1)
        self.description_length_ = 0.0
        self.cut_dims_ = None
        self.z_weight_ = None
        self.cut_gap_ = None

    @property
    def n_leaves(self) -> int:
        return len(self.coef)

    # -- code lengths ------------------------------------------------------------------------
    def _dl(self, n, sxx, sxz, szz, linear: bool):
        """DL (bits) of blocks, stats n (m,A), sxx (m,A,q,q), sxz (m,A,q,dz), szz (m,A,dz); sum over A."""
        m, A, q, dz = sxz.shape
        nn = np.maximum(n, 1.0)
        mean = sxz[..., -1, :] / nn[..., None]
        rss_c = np.maximum(szz - nn[..., None] * mean ** 2, 0.0)
        var_c = np.maximum(rss_c / nn[..., None], 1.0 / 12.0)
        log_n = np.log2(nn)
        w = self.z_weight_ if self.z_weight_ is not None else np.ones(dz)
        wz = w.sum()
        dl = 0.5 * nn * (wz * _LOG2_2PIE + (np.log2(var_c) * w).sum(-1)) + wz * log_n
        if linear and q > 1:
            reg = sxx + self.ridge * np.eye(q) * nn[..., None, None]
            coef = np.linalg.solve(reg.reshape(-1, q, q), sxz.reshape(-1, q, dz)).reshape(m, A, q, dz)
            rss_l = np.maximum(szz - (sxz * coef).sum(-2), 0.0)
            var_l = np.maximum(rss_l / nn[..., None], 1.0 / 12.0)
            dl_l = 0.5 * nn * (wz * _LOG2_2PIE + (np.log2(var_l) * w).sum(-1)) + 0.5 * (q + 1) * wz * log_n
            # A linear model needs enough points to be worth anything (its variance is otherwise 0).
            dl = np.where(n >= 2 * (q + 1), np.minimum(dl, dl_l), dl)
        dl = np.where(n > 0, dl + 1.0, 0.0)  # 1 bit: which family
        return dl.sum(-1)

    def _block_stats(self, P, Z, act):
        A = self.n_actions
        onehot = (act[:, None] == np.arange(A)[None]).astype(np.float64)  # (n, A)
        n = onehot.sum(0)[None]
        sxx = np.einsum("na,nq,nr->aqr", onehot, P, P)[None]
        sxz = np.einsum("na,nq,nk->aqk", onehot, P, Z)[None]
        szz = np.einsum("na,nk->ak", onehot, Z * Z)[None]
        return n, sxx, sxz, szz

    def _best_cut(self, Xn, P, Z, act, linear, min_gain=None):
        n, d = Xn.shape
        dims = self.cut_dims_ if self.cut_dims_ is not None else range(d)
        stats = self._block_stats(P, Z, act)
        parent_dl = float(self._dl(*stats, linear)[0])
        best = (0.0, -1, 0.0)
        if n < 2 * self.min_leaf:
            return parent_dl, best
        name_bits = math.log2(max(2, len(dims) * min(self.max_cuts, n)))
        A = self.n_actions
        onehot = (act[:, None] == np.arange(A)[None]).astype(np.float64)
        PP = P[:, :, None] * P[:, None, :] if linear else None
        PZ = P[:, :, None] * Z[:, None, :]
        ZZ = Z * Z
        for j in dims:
            order = np.argsort(Xn[:, j], kind="stable")
            xs = Xn[order, j]
            lo, hi = self.min_leaf, n - self.min_leaf
            # left = order[:i]; ties never split. ties "gap": values closer than the resolution to their
            # neighbour are ties, which in dense data leaves few cuts (PointMaze UMaze, 2.4k transitions,
            # resolution 0.01 m: 15 places along x where the sorted positions were more than 0.01 m apart,
            # none at the outer walls); "bins": values in one cell of the resolution are (283 places there).
            # Bins measured worse (UMaze seeds 0-8, session 8), so gap stays the default.
            gap = self.cut_gap_[j] if self.cut_gap_ is not None else 0.0
            if self.ties == "bins" and gap > 0:
                cells = np.floor((xs - xs[0]) / gap)
                cand = np.flatnonzero(cells[lo:hi + 1] != cells[lo - 1:hi]) + lo
            else:
                cand = np.flatnonzero(xs[lo:hi + 1] - xs[lo - 1:hi] > gap) + lo
            if len(cand) == 0:
                continue
            if len(cand) > self.max_cuts:
                cand = cand[np.linspace(0, len(cand) - 1, self.max_cuts).round().astype(int)]
            oh = onehot[order]
            idx = cand - 1
            cn = np.cumsum(oh, 0)[idx]
            cxz = np.cumsum(oh[:, :, None, None] * PZ[order][:, None], 0)[idx]
            czz = np.cumsum(oh[:, :, None] * ZZ[order][:, None], 0)[idx]
            cxx = np.cumsum(oh[:, :, None, None] * PP[order][:, None], 0)[idx] if linear else \
                np.zeros(cxz.shape[:3] + (cxz.shape[2],))
            dl_l = self._dl(cn, cxx, cxz, czz, linear)
            dl_r = self._dl(stats[0] - cn, (stats[1] - cxx) if linear else cxx, stats[2] - cxz, stats[3] - czz,
                            linear)
            gain = parent_dl - dl_l - dl_r - name_bits
            # A boundary is where the outcome changes, not where a smooth model fits a little better:
            # the cut must save min_gain bits per point of its smaller side.
            smaller = np.minimum(cand, n - cand)
            mg = self.min_gain if min_gain is None else min_gain
            gain = np.where(gain >= mg * smaller, gain, -np.inf)
            k = int(np.argmax(gain))
            if gain[k] > best[0]:
                i = cand[k]
                best = (float(gain[k]), j, 0.5 * (xs[i - 1] + xs[i]))
        return parent_dl, best

    def _prune(self, feature, left, right, node_dl, node_idx, cut_bits) -> None:
        """Bottom-up: a cut stays where the subtree below it saves at least min_gain bits per point of
        its smaller side (the rule _best_cut applies to one cut, applied to what the cut leads to);
        else its node becomes a leaf. Edits the node lists in place; sets self._reachable."""
        subtree_dl = list(node_dl)
        for node in range(len(feature) - 1, -1, -1):  # children have higher ids than their parent
            if feature[node] < 0:
                continue
            lc, rc = left[node], right[node]
            below = subtree_dl[lc] + subtree_dl[rc] + cut_bits[node]
            gain = node_dl[node] - below
            if gain > 0 and gain >= self.min_gain * min(len(node_idx[lc]), len(node_idx[rc])):
                subtree_dl[node] = below
            else:
                feature[node], left[node], right[node] = -1, -1, -1
        reachable = np.zeros(len(feature), bool)
        stack = [0]
        while stack:
            node = stack.pop()
            reachable[node] = True
            if feature[node] >= 0:
                stack += [left[node], right[node]]
        self._reachable = reachable
        self._subtree_dl = subtree_dl[0]

    @staticmethod
    def _design(Xn, linear):
        return np.hstack([Xn, np.ones((len(Xn), 1))]) if linear else np.ones((len(Xn), 1))

    def fit(self, X, actions, Z, cut_dims=None, z_weight=None, resolution=None) -> "ContextTree":
        """Grow best-first from the root; cut_dims: the state dims cuts may use (None: all);
        z_weight: (dz,) which outcome columns the description length counts (1) or only models (0);
        resolution: (d,) state resolution, values closer than it are never cut apart."""
        self.cut_dims_ = None if cut_dims is None else [int(j) for j in cut_dims]
        self.z_weight_ = None if z_weight is None else np.asarray(z_weight, np.float64)
        X = np.asarray(X, np.float64)
        Z = np.asarray(Z, np.float64)
        act = np.asarray(actions, np.int64)
        n, d = X.shape
        self.center = X.mean(0) if n else np.zeros(d)
        sd = X.std(0) if n else np.ones(d)
        self.scale = np.where(sd > 1e-12, sd, 1.0)
        Xn = (X - self.center) / self.scale
        self.cut_gap_ = None if resolution is None else np.asarray(resolution, np.float64) / self.scale
        linear = d + 1 <= _MAX_LINEAR_Q
        P = self._design(Xn, linear)
        # Grow best-first on any positive gain, then prune bottom-up by min_gain: a wall's contexts
        # need several cuts, and the first of them alone may save almost nothing (measured on
        # PointMaze Medium, 7.8k transitions: the best root cut saved 0.04 bits per point of its
        # smaller side, the tree below it 0.8 bits per point), so judging each cut by itself stopped
        # the growth at the root and left one context.
        # cut_rule "each": every cut must save min_gain bits per point of its smaller side by itself.
        grow_gain = 0.0 if self.cut_rule == "subtree" else None
        feature, threshold, left, right = [-1], [0.0], [-1], [-1]
        node_dl, node_idx, cut_bits = [0.0], [np.arange(n)], [0.0]
        frontier = []  # (node, point indices, dl, best cut): best-first growth up to max_leaves
        if n:
            dl, cut = self._best_cut(Xn, P, Z, act, linear, min_gain=grow_gain)
            frontier.append((0, np.arange(n), dl, cut))
            node_dl[0] = dl
        else:
            frontier.append((0, np.arange(0), 0.0, (0.0, -1, 0.0)))
        while len(frontier) < self.max_leaves:
            k = max(range(len(frontier)), key=lambda i: frontier[i][3][0])
            node, idx, dl, (gain, j, t) = frontier[k]
            if gain <= 0:
                break
            go_left = Xn[idx, j] <= t
            if min(go_left.sum(), (~go_left).sum()) < self.min_leaf:  # guards float rounding at t
                frontier[k] = (node, idx, dl, (0.0, -1, 0.0))
                continue
            frontier.pop(k)
            feature[node], threshold[node] = j, t
            children_dl = 0.0
            for side, sel in ((left, idx[go_left]), (right, idx[~go_left])):
                feature.append(-1)
                threshold.append(0.0)
                left.append(-1)
                right.append(-1)
                child = len(feature) - 1
                side[node] = child
                cdl, ccut = self._best_cut(Xn[sel], P[sel], Z[sel], act[sel], linear, min_gain=grow_gain)
                node_dl.append(cdl)
                node_idx.append(sel)
                cut_bits.append(0.0)
                children_dl += cdl
                frontier.append((child, sel, cdl, ccut))
            cut_bits[node] = dl - children_dl - gain  # the bits naming this cut
        self._prune(feature, left, right, node_dl, node_idx, cut_bits)
        frontier = [(node, node_idx[node], node_dl[node], None) for node in range(len(feature))
                    if feature[node] < 0 and self._reachable[node]]
        frontier.sort(key=lambda f: f[0])
        L, A, q, dz = len(frontier), self.n_actions, P.shape[1], Z.shape[1]
        leaf = np.full(len(feature), -1, np.int64)
        coef = np.zeros((L, A, q, dz))
        leaf_n = np.zeros((L, A))
        total = 0.0
        for li, (node, idx, dl, _) in enumerate(frontier):
            leaf[node] = li
            total += dl
            for a in range(A):
                sel = idx[act[idx] == a]
                leaf_n[li, a] = len(sel)
                if len(sel) == 0:
                    continue
                if linear and len(sel) >= 2 * (q + 1):
                    Pa = P[sel]
                    reg = Pa.T @ Pa + self.ridge * len(sel) * np.eye(q)
                    coef[li, a] = np.linalg.solve(reg, Pa.T @ Z[sel])
                else:
                    coef[li, a, -1] = Z[sel].mean(0)
        self.feature = np.array(feature, np.int64)
        self.threshold = np.array(threshold)
        self.left = np.array(left, np.int64)
        self.right = np.array(right, np.int64)
        self.leaf = leaf
        self.coef, self.leaf_n = coef, leaf_n
        self.description_length_ = float(total)
        return self

    # -- lookups -----------------------------------------------------------------------------
    def apply(self, X) -> np.ndarray:
        """Leaf (signature) of each state, vectorised over the rows of X."""
        X = np.atleast_2d(np.asarray(X, np.float64))
        Xn = (X - self.center) / self.scale
        node = np.zeros(len(X), np.int64)
        while True:
            rows = np.flatnonzero(self.feature[node] >= 0)
            if len(rows) == 0:
                break
            nd = node[rows]
            go_left = Xn[rows, self.feature[nd]] <= self.threshold[nd]
            node[rows] = np.where(go_left, self.left[nd], self.right[nd])
        return self.leaf[node]

    def apply_one(self, x: np.ndarray) -> int:
        xn = (x - self.center) / self.scale
        node = 0
        feature, threshold, left, right = self.feature, self.threshold, self.left, self.right
        while feature[node] >= 0:
            node = left[node] if xn[feature[node]] <= threshold[node] else right[node]
        return int(self.leaf[node])

    def predict(self, X, action: int) -> np.ndarray:
        """Outcome (epsilon units) the local model of (leaf, action) predicts for each state."""
        X = np.atleast_2d(np.asarray(X, np.float64))
        leaves = self.apply(X)
        P = self._design((X - self.center) / self.scale, self.coef.shape[2] > 1)
        return np.einsum("nq,nqk->nk", P, self.coef[leaves, action])

    def to_arrays(self) -> dict:
        return {"feature": self.feature, "threshold": self.threshold, "left": self.left, "right": self.right,
                "leaf": self.leaf, "coef": self.coef, "leaf_n": self.leaf_n, "center": self.center,
                "scale": self.scale}

    @classmethod
    def from_arrays(cls, arrays: dict, **params) -> "ContextTree":
        tree = cls(**params)
        for key, value in arrays.items():
            setattr(tree, key, value)
        return tree


# ---------------------------------------------------------------------------------------------
class ClassAgent:
    """The CLASS learning agent (module docstring). One env stream; act() also takes a batch of states.

    observation_space: flat Box (d,); action_space: Discrete(n). mode: "reward" (learn to collect
    reward, optimistic exploration) or "explore" (goal-less: seek what is least known).
    epsilon: outcome resolution per state dim (default default_resolution); reward_epsilon for r
    and done. known_after: tries of an action in a context before its model is trusted.
    max_contexts: cap of the partition (the DL decides below it). cut_dims: "slow" (default, see
    slow_dims), "all", or a list of state dims. max_states: representative states the planner keeps.
    state_dims: the observation dims the agent models (default all; e.g. a robot's pose, leaving out
    range sensors and the echo of the last command); every other parameter that names or sizes dims
    (epsilon, cut_dims, expected_change) then speaks of these dims, in this order.
    novelty: how far (typical steps) a prediction must leave the states seen to be unsure; support: how
    far (typical steps, fast dims included) from a try of the action its context's model is trusted
    (0: everywhere in the context); with support > 0 the greedy plan gives unsure pairs no value.
    cut_rule: "subtree" (default: the tree is grown on any gain, then a cut stays where what it leads
    to saves min_gain bits per point of its smaller side) or "each" (every cut must save that by
    itself; growth stops where no single cut does). cut_ties: which state values a cut never separates:
    "gap" (default: values closer than epsilon to their sorted neighbour, which leaves few places to cut
    once the states are dense) or "bins" (values in one cell of the resolution epsilon; measured worse on
    PointMaze UMaze, bench/RESULTS_learning.md session 8).
    replan_every: transitions between rebuilds of the plan on the same contexts (default 10; ROBOT_POSE_SETTINGS 25, as
    measured there): what the plan knows of the newest outcomes, e.g. that a press at rest against a wall did
    nothing, is at most this old (PointMaze UMaze seeds 0-9, bench/RESULTS_learning.md session 11: 4.3k env steps to
    80% against 4.8k with 25).
    slow_rule, slow_explained: see slow_dims. prefer_moving: among equally valued actions, those
    predicted to move the state come first (default; off for the robot, where it slowed learning).
    reward_model: where rewards and ends are predicted from: "near" (default: real outcomes of the
    action within a typical step, else the context's model within `novelty` typical steps of a real
    reward or end), "local" (real outcomes only) or "context" (the contexts' models everywhere, which
    generalise a bump penalty over a wall's context: the robot).
    stay_pays: whether a pair that leads back to its own representative counts its continuation (True:
    the robot, whose turns on the spot are no stays in its pose) or its reward alone (False, default).
    frontier: "model" (default: a prediction leaving the states seen is unsure) or "untried" (only where
    the action was also not tried within `novelty` typical steps of the state, any speed).
    safe_greedy: with support > 0, the greedy policy plans on its own values that also distrust steps
    whose predicted next state is more than `support` typical steps from every state seen (default off:
    measured worse, see bench/RESULTS_learning.md, session 6); training's "known way" never does.
    surprise: an outcome this many typical steps (slow dims) from the expected one rebuilds the plan
    within surprise_replan_every transitions instead of replan_every (0: off; single-stream observe()).
    reward_prior: outcomes of no reward (and no end) added to the real ones training's plans average the
    reward and end of a (state, action) from (1: a reward seen in 1 of 1 tries is worth 0.5, one seen in 8 of 8
    tries 0.89; default 0, the plain mean: 1 measured worse in training, bench/RESULTS_learning.md session 7).
    greedy_reward: what the greedy policy (act(greedy=True)) plans on: "plan" (training's values), "local"
    (default: its own values, with rewards and ends the means of the action's real outcomes near the state
    with greedy_prior outcomes of nothing added, so that it goes where the reward always came, not where it
    came once; the contexts' models as in training elsewhere) or "arrival" (rewards and ends of where a step
    arrives, any action or speed, with greedy_prior). Its values are computed at its first act on a plan.
    greedy_fallback: with support > 0, where the greedy plan knows no way (every value <= 0), the greedy
    policy takes the values of a plan that trusts the contexts' models away from their tries (default on).
    Training never uses these three: env steps to 80% are as without them.
    explore_bonus: in explore mode, each (state, action) is worth optimism / (1 + N)^explore_power (0.5), N the
    kept states within a typical step of its predicted next state (slow dims), plus where it leads; unsure (worth
    optimism / (1 - gamma)) only where the action is untried in its context (default on; off: the frontier of
    unsure pairs as in reward mode's optimism, and ROBOT_POSE_SETTINGS's).
    exploit_warm: whether the plans of known ways (training's "exploit", the greedy "safe") start from the previous
    plan's values (True: ROBOT_POSE_SETTINGS, as measured there) or from zero (default): warm-started, values that
    no way supports any more linger below the sweeps' tolerance, and training took them for a known way.
    reward_bonus: reward mode's optimistic plan as goal-less exploration's: the visit bonus on top of the rewards,
    unsure only where the action is untried in its context (default off: measured no better on PointMaze,
    bench/RESULTS_learning.md session 9); the known-way plans are unchanged.
    successors: how many representatives a predicted next state leads to (its nearest, weighted by a Gaussian of
    their distance over half a typical step; default 4): 1 (the nearest alone, ROBOT_POSE_SETTINGS) snaps every
    prediction, so that where a step moves less than a representative's cell (from rest) the plan's ways are made
    of snapping errors (PointMaze Medium seed 3, session 9: predicted moves of 0.03 m snapped 0.4-0.7 typical steps
    off, and training's "known way" from the start room, worth gamma^86, wiggled there). Reward mode only: the
    goal-less plan keeps the nearest (measured worse with 4).
    train_known: which plan training follows where it knows a way to the reward: "exploit" (default: its own known-way
    plan) or the greedy policy's, "greedy" (with its lenient fallback) or "greedy-strict" (without); measured no
    better on PointMaze (bench/RESULTS_learning.md, session 10).
    episode_memory: training's plans (optimistic and known-way) expect no reward and no end where a step of the current
    episode arrived without one, within this many typical steps (slow dims; default 1, 0: off, as for the robot; 2, the
    default until session 13, forgot more of the goal's cell: PointMaze UMaze seeds 0-4 3.78k env steps to 80% against
    3.89k, seeds 0-19 4.42k against 4.50k, Medium seeds 0-4 7.9k against 8.0k, bench/RESULTS_learning.md session 13):
    where the reward's place moves from episode to episode unseen (PointMaze's goal, +-0.25 m), a place passed by
    without reward in this episode will not pay later in it, so the plan looks elsewhere (or explores) instead of
    returning there. Single-stream observe() only (an episode ends at terminated or truncated, and the plan is
    rebuilt then); a reward the plan expected and did not get rebuilds it like a surprise. The greedy policy learns
    nothing from its steps; it keeps a memory of its own episode only where told them (greedy_memory).
    greedy_memory: the same memory for the greedy policy, within this many typical steps (default 0.5; 0: off, as for the
    robot; 2, training's radius then, measured worse: a pass along the wall beside the goal forgot the goal's whole cell), where it is told its own steps (observe_greedy; the benchmark's greedy episodes): within a greedy episode it
    expects no reward where a step of this episode arrived without one (its values recomputed where a reward it expected
    did not come, and every surprise_replan_every steps near where rewards were seen), and an action it already took
    from about this state in this episode comes after the others. Nothing is learnt; the episode's end forgets it.
    PointMaze Medium held-out seed 5 (bench/RESULTS_learning.md session 12): greedy success 0.26 -> 0.9+.
    planner_metric: how the planner measures distances between states: "spread" (each dim over its
    spread, the default) or "step" (the slow dims in units of their own typical move: for a robot whose
    heading turns by a fixed angle while it moves a fixed distance).
    """

    MODES = ("reward", "explore")
    REWARD_MODELS = ("near", "local", "context", "arrival")

    def __init__(self, observation_space, action_space, mode: str = "reward", gamma: float = 0.97,
                 known_after: int = 1, epsilon=None, reward_epsilon: float = 0.01,
                 max_contexts: int = 128, min_context_size: int | None = None, min_gain: float = 0.25,
                 refit_growth: float = 0.1, refit_min: int = 40, replan_every: int = 10, max_states: int = 8000,
                 max_transitions: int = 200_000, cut_dims="slow", slow_factor: float = 2.0,
                 slow_rule: str = "explained", slow_explained: float = 0.5,
                 fast_weight: float = 0.5, optimism: float = 1.0, local_neighbours: int = 8, novelty: float = 2.0,
                 support: float = 2.0, cut_rule: str = "subtree", cut_ties: str = "gap", prefer_moving: bool = True,
                 reward_model: str = "near", stay_pays: bool = False, frontier: str = "model",
                 safe_greedy: bool = False, surprise: float = 0.5, surprise_replan_every: int = 5,
                 reward_prior: float = 0.0, greedy_reward: str = "local", greedy_prior: float = 1.0,
                 greedy_fallback: bool = True, explore_bonus: bool = True, explore_power: float = 0.5,
                 exploit_warm: bool = False, reward_bonus: bool = False, successors: int = 4, train_known: str = "exploit",
                 episode_memory: float = 1.0, greedy_memory: float = 0.5,
                 state_dims=None, planner_metric: str = "spread", seed: int = 0):
        lo, hi, d_obs = _finite_box(observation_space)
        if state_dims is None:
            keep = np.arange(d_obs)
        else:
            keep = np.asarray(state_dims)
            if keep.ndim != 1 or len(keep) == 0 or not np.issubdtype(keep.dtype, np.integer) \
                    or keep.min() < 0 or keep.max() >= d_obs or len(np.unique(keep)) != len(keep):
                raise ValueError(f"state_dims must be distinct observation dims in [0, {d_obs}), got {state_dims!r}")
        self.observation_dim = d_obs
        self.state_dims = None if state_dims is None else [int(j) for j in keep]
        self._keep = None if state_dims is None else keep.astype(np.int64)
        full_eps = default_resolution(observation_space)
        self.observation_low, self.observation_high = lo, hi  # the whole observation box
        d = len(keep)
        n_actions = getattr(action_space, "n", None)
        if n_actions is None or int(n_actions) < 1:
            raise ValueError(f"action_space must be Discrete(n >= 1), got {action_space!r}")
        if mode not in self.MODES:
            raise ValueError(f"mode must be one of {self.MODES}, got {mode!r}")
        if not 0.0 < gamma < 1.0:
            raise ValueError(f"gamma must be in (0, 1), got {gamma!r}")
        for name, v in (("known_after", known_after), ("max_contexts", max_contexts), ("refit_min", refit_min),
                        ("replan_every", replan_every),
                        ("max_states", max_states), ("max_transitions", max_transitions)):
            if isinstance(v, bool) or int(v) != v or int(v) < 1:
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        if not (refit_growth >= 0 and reward_epsilon > 0 and min_gain >= 0 and 0 <= fast_weight <= 1):
            raise ValueError("refit_growth and min_gain must be >= 0, reward_epsilon > 0, fast_weight in [0, 1]")
        if not slow_factor >= 1.0:
            raise ValueError(f"slow_factor must be >= 1, got {slow_factor!r}")
        if epsilon is None:
            eps = full_eps[keep]
        else:
            eps = np.asarray(epsilon, np.float64)
            eps = eps[keep] if eps.shape == (d_obs,) and d_obs != d else np.broadcast_to(eps, (d,)).copy()
        if not np.all(np.isfinite(eps) & (eps > 0)):
            raise ValueError("epsilon must be positive and finite")
        if not (isinstance(cut_dims, str) and cut_dims in ("slow", "all")):
            if isinstance(cut_dims, str):
                raise ValueError(f'cut_dims must be "slow", "all" or a list of state dims, got {cut_dims!r}')
            dims = np.asarray(cut_dims)
            if dims.ndim != 1 or len(dims) == 0 or not np.issubdtype(dims.dtype, np.integer) \
                    or dims.min() < 0 or dims.max() >= d:
                raise ValueError(f'cut_dims must be "slow", "all" or a list of state dims in [0, {d}), got {cut_dims!r}')
            cut_dims = [int(j) for j in dims]
        self.dim = d  # modelled state dims
        self.n_actions = int(n_actions)
        self.mode = mode
        self.gamma = float(gamma)
        self.known_after = int(known_after)
        self.epsilon = eps
        self.reward_epsilon = float(reward_epsilon)
        self.max_contexts = int(max_contexts)
        self.min_context_size = int(min_context_size) if min_context_size else max(10, 2 * (d + 2))
        self.min_gain = float(min_gain)
        self.refit_growth = float(refit_growth)
        self.refit_min = int(refit_min)
        self.replan_every = int(replan_every)
        self.max_states = int(max_states)
        self.max_transitions = int(max_transitions)
        self.cut_dims = cut_dims
        self.slow_factor = float(slow_factor)
        if slow_rule not in ("explained", "ratio"):
            raise ValueError(f'slow_rule must be "explained" or "ratio", got {slow_rule!r}')
        if not 0.0 < slow_explained < 1.0:
            raise ValueError(f"slow_explained must be in (0, 1), got {slow_explained!r}")
        self.slow_rule = slow_rule
        self.slow_explained = float(slow_explained)
        self.fast_weight = float(fast_weight)
        if not optimism > 0:
            raise ValueError(f"optimism must be > 0, got {optimism!r}")
        self.optimism = float(optimism)
        if isinstance(local_neighbours, bool) or int(local_neighbours) != local_neighbours or local_neighbours < 1:
            raise ValueError(f"local_neighbours must be an int >= 1, got {local_neighbours!r}")
        self.local_neighbours = int(local_neighbours)
        if not novelty > 0:
            raise ValueError(f"novelty must be > 0, got {novelty!r}")
        self.novelty = float(novelty)
        if not support >= 0:
            raise ValueError(f"support must be >= 0 (0: off), got {support!r}")
        self.support = float(support)
        if cut_rule not in ContextTree.CUT_RULES:
            raise ValueError(f"cut_rule must be one of {ContextTree.CUT_RULES}, got {cut_rule!r}")
        self.cut_rule = cut_rule
        if cut_ties not in ContextTree.TIES:
            raise ValueError(f"cut_ties must be one of {ContextTree.TIES}, got {cut_ties!r}")
        self.cut_ties = cut_ties
        self.prefer_moving = bool(prefer_moving)
        if reward_model not in self.REWARD_MODELS:
            raise ValueError(f"reward_model must be one of {self.REWARD_MODELS}, got {reward_model!r}")
        self.reward_model = reward_model
        self.stay_pays = bool(stay_pays)
        if frontier not in ("model", "untried"):
            raise ValueError(f'frontier must be "model" or "untried", got {frontier!r}')
        self.frontier = frontier
        self.safe_greedy = bool(safe_greedy)
        if not surprise >= 0:
            raise ValueError(f"surprise must be >= 0 (0: off), got {surprise!r}")
        self.surprise = float(surprise)
        if isinstance(surprise_replan_every, bool) or int(surprise_replan_every) != surprise_replan_every \
                or surprise_replan_every < 1:
            raise ValueError(f"surprise_replan_every must be an int >= 1, got {surprise_replan_every!r}")
        self.surprise_replan_every = int(surprise_replan_every)
        if not (reward_prior >= 0 and math.isfinite(reward_prior)):
            raise ValueError(f"reward_prior must be finite and >= 0 (0: off), got {reward_prior!r}")
        self.reward_prior = float(reward_prior)
        if greedy_reward not in ("plan", "local", "arrival"):
            raise ValueError(f'greedy_reward must be "plan", "local" or "arrival", got {greedy_reward!r}')
        self.greedy_reward = greedy_reward
        if not (greedy_prior >= 0 and math.isfinite(greedy_prior)):
            raise ValueError(f"greedy_prior must be finite and >= 0 (0: off), got {greedy_prior!r}")
        self.greedy_prior = float(greedy_prior)
        self.greedy_fallback = bool(greedy_fallback)
        self.explore_bonus = bool(explore_bonus)
        if not (explore_power > 0 and math.isfinite(explore_power)):
            raise ValueError(f"explore_power must be finite and > 0, got {explore_power!r}")
        self.explore_power = float(explore_power)
        self.exploit_warm = bool(exploit_warm)
        self.reward_bonus = bool(reward_bonus)
        if isinstance(successors, bool) or int(successors) != successors or successors < 1:
            raise ValueError(f"successors must be an int >= 1, got {successors!r}")
        self.successors = int(successors)
        if train_known not in ("exploit", "greedy", "greedy-strict"):
            raise ValueError(f'train_known must be "exploit", "greedy" or "greedy-strict", got {train_known!r}')
        self.train_known = train_known
        if not (episode_memory >= 0 and math.isfinite(episode_memory)):
            raise ValueError(f"episode_memory must be finite and >= 0 (0: off), got {episode_memory!r}")
        self.episode_memory = float(episode_memory)
        if not (greedy_memory >= 0 and math.isfinite(greedy_memory)):
            raise ValueError(f"greedy_memory must be finite and >= 0 (0: off), got {greedy_memory!r}")
        self.greedy_memory = float(greedy_memory)
        if planner_metric not in ("spread", "step"):
            raise ValueError(f'planner_metric must be "spread" or "step", got {planner_metric!r}')
        self.planner_metric = planner_metric
        self.seed = int(seed)
        self.rng = np.random.default_rng(seed)
        cap = 1024
        self._S = np.zeros((cap, d))
        self._S2 = np.zeros((cap, d))
        self._A = np.zeros(cap, np.int64)
        self._R = np.zeros(cap)
        self._D = np.zeros(cap, bool)
        self._n = 0
        self._fitted_at = 0
        self._seen_reward = False
        self.tree = self._new_tree()
        self._tries = np.zeros((1, self.n_actions))  # (context, action) tries on the current contexts
        self._planner = None
        self._planned_at = 0
        self._slow = None
        self._last_action = -1
        self._last_greedy = -1
        self._episode_start = 0  # first kept transition of the current episode (observe(); episode_memory)
        self._forget_greedy_episode()

    # -- public read-outs ---------------------------------------------------------------------
    @property
    def n_contexts(self) -> int:
        """Contexts of the shared partition (the agent's memory of the world's structure)."""
        return int(self.tree.n_leaves)

    @property
    def n_signatures(self) -> int:
        """Contexts that hold at least one kept transition."""
        return int((self._tries.sum(1) > 0).sum())

    @property
    def n_transitions(self) -> int:
        return self._n

    def contexts(self, observation):
        """Context of a state (int), or (n,) for a batch. The actions share their cuts, so the
        context is also the state's signature; tries(observation) says what is known there."""
        X = self._check_states(observation)
        out = self.tree.apply(X)
        return int(out[0]) if np.ndim(observation) == 1 else out

    def tries(self, observation) -> np.ndarray:
        """(A,) how often each action was tried in the context of this state."""
        return self._tries[self.contexts(observation)].copy()

    def expected_change(self, observation, action) -> np.ndarray:
        """s' - s the agent expects of `action` (what the planner uses): the mean of its real outcomes
        within a typical step where it was tried there, else its context's local linear model."""
        a = self._check_action(action)
        X = self._check_states(observation)
        if self._planner is None:
            out = np.zeros((len(X), self.dim))
        else:
            nxt = self._predict_with_outcomes(X, self.tree.apply(X))[0]
            out = nxt[:, a] - X
        return out[0] if np.ndim(observation) == 1 else out

    def expected_reward(self, observation, action):
        """Reward the agent's planner expects of `action` from this state (float, or (n,) for a batch):
        the mean of real outcomes within a typical step, else its context's model where reward_model
        allows it (see reward_model), else 0."""
        a = self._check_action(action)
        X = self._check_states(observation)
        if self._planner is None:
            out = np.zeros(len(X))
        else:
            out = self._predict_with_outcomes(X, self.tree.apply(X))[1][:, a]
        return float(out[0]) if np.ndim(observation) == 1 else out

    # -- validation ---------------------------------------------------------------------------
    def _new_tree(self) -> "ContextTree":
        """An unfitted ContextTree with this agent's settings."""
        return ContextTree(self.n_actions, self.min_context_size, self.max_contexts, min_gain=self.min_gain,
                           cut_rule=self.cut_rule, ties=self.cut_ties)

    def _check_states(self, states) -> np.ndarray:
        """Validated observations as (n, observation dims), reduced to the modelled state_dims."""
        X = np.asarray(states, np.float64)
        if X.ndim == 1:
            X = X[None]
        if X.ndim != 2 or X.shape[1] != self.observation_dim:
            raise ValueError(f"states must have {self.observation_dim} dimensions, got shape {np.shape(states)}")
        if self._keep is not None:
            X = X[:, self._keep]
        if not np.all(np.isfinite(X)):
            raise ValueError("states must be finite")
        return X

    def _check_action(self, action) -> int:
        if isinstance(action, (bool, np.bool_)) or np.ndim(action) != 0 or int(action) != action \
                or not 0 <= int(action) < self.n_actions:
            raise ValueError(f"action must be an int in [0, {self.n_actions}), got {action!r}")
        return int(action)

    # -- the model ------------------------------------------------------------------------------
    def slow_dims(self) -> np.ndarray | None:
        """State dims that change slowly under actions (mean |s' - s| over their spread): where the
        robot is, not how fast it goes. With cut_dims="slow", contexts are cut along these only, and
        only the change of these (plus reward and done) decides the cuts: a context cut along a fast
        dim is left after one step whatever the action. slow_rule "explained" (default): slow = the dims
        whose change a linear model of the state explains for more than 1 - slow_explained of its variance
        (positions, whose change is their velocity); where none is, or with slow_rule "ratio": the dims
        whose ratio is within slow_factor of the slowest's."""
        if self.cut_dims == "all":
            return None
        if self.cut_dims != "slow":
            return np.asarray(self.cut_dims, np.int64)
        n = self._n
        if n < 2:
            return None
        S, dS = self._S[:n], self._S2[:n] - self._S[:n]
        spread = S.std(0)
        moving = spread > 1e-12
        if not moving.any():
            return None
        if self.slow_rule == "explained" and n > self.dim + 1:
            # A slow dim integrates others: its change is mostly a linear function of the state (a
            # position's change is its velocity times the step), while a fast dim's change is mostly the
            # action's (a velocity's change is the push). Measured on PointMaze UMaze seed 2, 3.2k
            # transitions: unexplained variance 0.05 / 0.13 (x, y) against 0.73 / 0.80 (vx, vy), where
            # the ratio rule below (x 0.16, y 0.07, vx 0.23, vy 0.27) called x fast from the 20th episode
            # on: its contexts were bands of y alone, 8 of them, with both ends of each corridor in one.
            # (All dims, the dim's own included: a dim whose change is a linear function of itself, a velocity
            # that is stopped or decays alone, counts as slow too. Regressing on the other dims only was
            # measured: UMaze seeds 0-4 7.3k env steps to 80% instead of 6.2k, session 8.)
            X = np.hstack([S, np.ones((n, 1))])
            coef, *_ = np.linalg.lstsq(X, dS, rcond=None)
            unexplained = (dS - X @ coef).var(0) / np.maximum(dS.var(0), 1e-300)
            slow = np.flatnonzero(moving & (dS.std(0) > 1e-12) & (unexplained <= self.slow_explained))
            if len(slow):
                return slow
        step = np.abs(dS).mean(0)
        ratio = np.where(moving, step / np.where(moving, spread, 1.0), np.inf)
        return np.flatnonzero(ratio <= self.slow_factor * ratio[moving].min())

    def _outcomes(self, n: int) -> np.ndarray:
        """z = [s' - s (epsilon units), r, done (reward_epsilon units)] of the first n transitions."""
        return np.hstack([(self._S2[:n] - self._S[:n]) / self.epsilon,
                          self._R[:n, None] / self.reward_epsilon,
                          self._D[:n, None] / self.reward_epsilon])

    def refit(self) -> None:
        """Re-decompose the contexts from the kept transitions, then rebuild the planner and plan."""
        n = self._n
        slow = self.slow_dims()
        weight = np.ones(self.dim + 2)
        if slow is not None:
            weight[:self.dim] = 0.0
            weight[slow] = 1.0
        # A new tree, not the old one refitted in place: a published copy of this agent (ClassPolicy)
        # may be acting on the old one in another thread.
        self.tree = self._new_tree().fit(
            self._S[:n], self._A[:n], self._outcomes(n), cut_dims=slow, z_weight=weight, resolution=self.epsilon)
        self._fitted_at = n
        self._tries = np.zeros((self.tree.n_leaves, self.n_actions))
        if n:
            np.add.at(self._tries, (self.tree.apply(self._S[:n]), self._A[:n]), 1.0)
        self._slow = slow
        self._build_planner()

    def _predict_all(self, X, leaves):
        """Predicted next states (n, A, d), rewards (n, A), done probabilities (n, A) of every action."""
        tree = self.tree
        P = tree._design((X - tree.center) / tree.scale, tree.coef.shape[2] > 1)
        Z = np.einsum("nq,naqk->nak", P, tree.coef[leaves])
        if Z.shape[2] < self.dim + 2:
            Z = np.zeros((len(X), self.n_actions, self.dim + 2))
        nxt = X[:, None, :] + Z[:, :, :self.dim] * self.epsilon
        rew = Z[:, :, self.dim] * self.reward_epsilon
        done = np.clip(Z[:, :, self.dim + 1] * self.reward_epsilon, 0.0, 1.0)
        return nxt, rew, done

    def _build_planner(self, n: int | None = None, values: dict | None = None) -> None:
        """Value iteration over representative states (kept next-states) with the contexts' local
        models: each (state, action) leads to the representative nearest the predicted next state.
        Optimism (value v_max) where the action is not known in its context, or where the prediction
        leaves the states seen so far (further than a typical step from any representative)."""
        from scipy.spatial import cKDTree

        n = self._n if n is None else n  # restore rebuilds the planner of a snapshot's first n transitions
        previous = self._planner
        if n == 0:
            self._planner = None
            return
        spread = self._S[:n].std(0)
        metric = 1.0 / np.where(spread > 1e-12, spread, 1.0)
        slow = self._slow if self._slow is not None else np.arange(self.dim)
        fast = np.setdiff1d(np.arange(self.dim), slow)
        if self.planner_metric == "step":
            # Slow dims in units of their own typical move (the mean |s' - s| of the transitions that
            # moved them by more than their resolution), so that a 45 degree turn of a heading and a
            # step forward both count one; fast dims keep their weight relative to the slow ones.
            dS = np.abs(self._S2[:n][:, slow] - self._S[:n][:, slow])
            moved = dS > self.epsilon[slow]
            count = moved.sum(0)
            typical = np.where(count > 0, (dS * moved).sum(0) / np.maximum(count, 1), spread[slow])
            typical = np.where(typical > 1e-12, typical, 1.0)
            rescale = float(np.mean(typical * metric[slow]))  # keeps the slow dims' mean weight
            metric[slow] = rescale / typical
        metric[fast] *= self.fast_weight  # how fast it goes matters less than where it is
        step = np.linalg.norm(((self._S2[:n] - self._S[:n]) * metric)[:, slow], axis=1)
        reach = max(float(step.mean()), 1e-9)  # a typical step (the mean: pushes against a wall move ~nothing)
        # Representatives: the kept next states, one per cell of half a typical step (in the metric),
        # so that a step leads to another representative; terminal ones are all kept. The cell grows
        # when more than max_states would be kept (memory follows the explored volume, bounded).
        scaled = self._S2[:n] * metric
        cell = 0.5 * reach
        while True:
            _, first = np.unique(np.floor(scaled / cell).astype(np.int64), axis=0, return_index=True)
            if len(first) <= self.max_states:
                break
            cell *= 1.5
        idx = np.union1d(first, np.flatnonzero(self._D[:n]))
        reps = self._S2[idx]
        terminal = self._D[idx]
        kd = cKDTree(reps * metric)
        kd_slow = cKDTree((reps * metric)[:, slow])  # where the states seen so far are
        # Each action's own outcomes, for states near where it was tried (they beat any model there).
        local = []
        S, A = self._S[:n], self._A[:n]
        for a in range(self.n_actions):
            sel = np.flatnonzero(A == a)
            if len(sel) == 0:
                local.append(None)
                continue
            local.append((cKDTree(S[sel] * metric), self._S2[sel] - S[sel], self._R[sel], self._D[sel].astype(float),
                          cKDTree((S[sel] * metric)[:, slow]) if self.frontier == "untried" else None))
        event = np.flatnonzero((self._R[:n] != 0) | self._D[:n])  # where rewards and ends were seen
        kd_event = cKDTree((S[event] * metric)[:, slow]) if len(event) else None
        arrival = None
        if self.reward_model == "arrival" or self.greedy_reward == "arrival":  # where each transition arrived (slow dims), with its reward and end
            arrival = (cKDTree((self._S2[:n] * metric)[:, slow]), self._R[:n].copy(), self._D[:n].astype(float))
        # goal-less: where the kept states are (slow dims), for how often a predicted next state was visited
        kd_visits = cKDTree((S * metric)[:, slow]) if self._bonus_on() or self._reward_bonus_on() else None
        kd_episode = None
        if self.episode_memory > 0 and self.mode == "reward" and self._seen_reward and self._episode_start < n:
            # episode_memory: where this episode's steps arrived without a reward or an end (slow dims)
            ep = np.arange(self._episode_start, n)
            ep = ep[(self._R[ep] == 0) & ~self._D[ep]]
            if len(ep):
                kd_episode = cKDTree((self._S2[ep] * metric)[:, slow])
        self._planner = {"reps": reps, "terminal": terminal, "metric": metric, "kd": kd, "slow": slow,
                         "reach": reach, "local": local, "kd_slow": kd_slow, "kd_event": kd_event,
                         "arrival": arrival, "kd_visits": kd_visits, "kd_episode": kd_episode}
        self._planned_at = n
        if values is None:
            self._plan(previous)
        else:
            self._planner.update(values)

    def _predict_with_outcomes(self, X, leaves, prior: float | None = None):
        """Every action's predicted next state, reward, done for states X, and where they come from
        real outcomes (at least known_after tries within a typical step) instead of the context's model."""
        pl = self._planner
        nxt, rew, done = self._predict_all(X, leaves)
        m = self.known_after
        Xm = X * pl["metric"]
        local_known = np.zeros((len(X), self.n_actions), bool)
        k = max(m, self.local_neighbours)
        for a, loc in enumerate(pl["local"]):
            if loc is None or loc[0].n < m:
                continue
            kk = min(k, loc[0].n)
            dist, nb = loc[0].query(Xm, k=kk, distance_upper_bound=pl["reach"])
            dist, nb = dist.reshape(len(X), kk), nb.reshape(len(X), kk)
            found = np.isfinite(dist)
            ok = found.sum(1) >= m
            if ok.any():
                # Mean over up to k real outcomes within reach: rewards and ends are stochastic where
                # part of the world is hidden (PointMaze's goal moves by +-0.25 m from episode to episode).
                w = found[ok].astype(float)
                count = w.sum(1, keepdims=True)
                nbk = np.where(found[ok], nb[ok], 0)
                nxt[ok, a] = X[ok] + np.einsum("nk,nkd->nd", w / count, loc[1][nbk])
                # Rewards and ends: the mean with reward_prior outcomes of nothing added, so that a reward
                # seen once counts less than one seen every time (PointMaze UMaze seed 3, session 7: greedy
                # episodes rode the wall past the goal cell, where one of two tries had paid, instead of
                # crossing its centre, where every try paid; 24 of 100 failed).
                wr = w / (count + (self.reward_prior if prior is None else prior))
                rew[ok, a] = (wr * loc[2][nbk]).sum(1)
                done[ok, a] = (wr * loc[3][nbk]).sum(1)
                local_known[ok, a] = True
        if self.reward_model == "arrival" and pl.get("arrival") is not None:
            rew, done = self._arrival_rewards(nxt, prior)
        elif self.reward_model != "context":
            # A goal is a point event: a context's model spreads its one reward over the whole context
            # (measured on PointMaze Medium seed 3: a constant model of 1 reward in 3 tries predicted
            # r = 0.33 at the far side of a wall from the goal, and greedy episodes went there for 10k
            # env steps). "local": rewards and ends come from real outcomes near the state only;
            # "near": also from the context's model within `novelty` typical steps of a real reward or end.
            trusted = local_known
            if self.reward_model == "near":
                kd_event = pl.get("kd_event")
                if kd_event is not None:
                    gap, _ = kd_event.query((X * pl["metric"])[:, pl["slow"]],
                                            distance_upper_bound=self.novelty * pl["reach"])
                    trusted = trusted | np.isfinite(gap)[:, None]
            rew = np.where(trusted, rew, 0.0)
            done = np.where(trusted, done, 0.0)
        return nxt, rew, done, local_known

    def _arrival_rewards(self, nxt, prior: float | None = None):
        """Rewards and ends as properties of where a step arrives: the mean over the transitions (any
        action, any speed) that arrived within a typical step of each predicted next state (nxt (n, A, d)).
        Where the goal moves between episodes, a place passed often without reward is worth little
        however it was once rewarded, and where every arrival paid is worth most."""
        pl = self._planner
        kd_arr, r_arr, d_arr = pl["arrival"]
        k = min(self.local_neighbours, kd_arr.n)
        flat = (nxt.reshape(-1, self.dim) * pl["metric"])[:, pl["slow"]]
        dist, nb = kd_arr.query(flat, k=k, distance_upper_bound=pl["reach"])
        dist, nb = dist.reshape(len(flat), k), nb.reshape(len(flat), k)
        found = np.isfinite(dist)
        w = found / np.maximum(found.sum(1, keepdims=True) + (self.reward_prior if prior is None else prior), 1.0)
        nbk = np.where(found, nb, 0)
        shape = nxt.shape[:2]
        return (w * r_arr[nbk]).sum(1).reshape(shape), (w * d_arr[nbk]).sum(1).reshape(shape)

    def _successors(self, X, leaves, greedy: bool = False, episode: bool = False, memory=None):
        """For states X and every action: the representative nearest the predicted next state, and
        whether the prediction is trusted. Where the action was tried known_after times within a
        typical step of the state, the prediction is the mean of those real outcomes (trusted);
        else the context's local model predicts, trusted only if the action was tried known_after
        times in that context and the prediction stays among the states seen (not novel)."""
        pl = self._planner
        greedy = greedy and self._greedy_arrival()
        nxt, rew, done, local_known = self._predict_with_outcomes(X, leaves, self.greedy_prior if greedy else None)
        if greedy and self.greedy_reward == "arrival":
            rew, done = self._arrival_rewards(nxt, self.greedy_prior)
        flat = nxt.reshape(-1, self.dim) * pl["metric"]
        shape = (len(X), self.n_actions)
        # goal-less mode keeps the nearest alone: with 4, one life on the 13 x 13 corridor visited 38, 71, 36 cells
        # (seeds 0-2) against 71, 65, 71 (session 9)
        K = min(self.successors if self.mode == "reward" else 1, len(pl["reps"]))
        snap, j = pl["kd"].query(flat, k=K)
        snap, j = snap.reshape(-1, K), j.reshape(shape + (K,))
        if K == 1:
            w = np.ones(j.shape)
        else:
            # successors > 1: the predicted next state leads to its K nearest representatives, weighted by a
            # Gaussian of their distance over the representatives' cell (half a typical step): the value of
            # a prediction is interpolated, not the value of whichever representative is nearest.
            w = np.exp(-0.5 * (snap / (0.5 * pl["reach"])) ** 2 + 0.5 * (snap[:, :1] / (0.5 * pl["reach"])) ** 2)
            w = (w / w.sum(1, keepdims=True)).reshape(j.shape)
        snap = snap[:, 0]
        gap, _ = pl["kd_slow"].query(flat[:, pl["slow"]])
        if self._bonus_on():
            rew = self._visit_bonus(flat[:, pl["slow"]]).reshape(shape)
        kd_ep, radius = (memory, self.greedy_memory) if memory is not None else \
            (pl.get("kd_episode") if episode else None, self.episode_memory)
        if kd_ep is not None:
            # episode_memory: training's plans expect no reward (and no end) where a step of this episode arrived
            # without one (within episode_memory typical steps): a reward that comes only some of the times
            # (PointMaze's goal moves from episode to episode, unseen) is not where this episode passed it by.
            # memory: the greedy episode's own arrivals (greedy_memory, observe_greedy), the same rule.
            gap_ep, _ = kd_ep.query(flat[:, pl["slow"]], distance_upper_bound=radius * pl["reach"])
            missed = np.isfinite(gap_ep).reshape(shape)
            rew = np.where(missed, 0.0, rew)
            done = np.where(missed, 0.0, done)
        novel = (gap > self.novelty * pl["reach"]).reshape(shape)
        # goal-less with a visit bonus, a novel prediction is paid by the bonus (nobody was there), not
        # by optimism: where a context's model predicted a way through a wall, the frontier stayed there
        unsure = ~local_known & ((self._tries[leaves] < self.known_after) | (novel & ~self._bonus_on()))
        if self.frontier == "untried":
            # The frontier is only where the action was not tried within `novelty` typical steps (where
            # the robot is, any speed): a context's model that predicts a way through a wall, or a new
            # context whose actions have no tries yet, is no frontier where the action was tried near.
            Xs = (X * pl["metric"])[:, pl["slow"]]
            for a, loc in enumerate(pl["local"]):
                if loc is not None:
                    dist, _ = loc[4].query(Xs, k=1, distance_upper_bound=self.novelty * pl["reach"])
                    unsure[:, a] &= ~np.isfinite(dist)
        unsure_greedy = unsure
        if self.support > 0 and not self._bonus_on():  # goal-less with a visit bonus: no speed-wise frontier
            # A context's model is trusted only near where the action was tried (within `support`
            # typical steps, fast dims included): one try at speed says little about the same action
            # at rest (a constant model of s' - s from pushes at 5 m/s predicted that a push from rest
            # against a wall would reach 5 m/s, and greedy episodes followed that to the end).
            Xm = X * pl["metric"]
            for a, loc in enumerate(pl["local"]):
                if loc is None:
                    unsure[:, a] = True
                    continue
                dist, _ = loc[0].query(Xm, k=1, distance_upper_bound=self.support * pl["reach"])
                unsure[:, a] |= ~np.isfinite(dist)
            # For the greedy plan, nor is a step whose predicted next state is not among the states seen (fast dims included):
            # its nearest representative can be far from it (measured on PointMaze Medium seed 2: from
            # (-0.56, 0.37) at (4.8, -5.2) m/s the next state's nearest representative lay 0.7 m on, past
            # a wall's corner, and greedy episodes followed that way into a dead end).
            # (The optimistic plan keeps such steps: treating them as unsure there delayed the U-maze's
            # first reward.)
            unsure_greedy = unsure | (snap > self.support * pl["reach"]).reshape(shape)
        # How far each action is predicted to move the state (slow dims, in typical steps): ~0 where
        # it pushes against a wall.
        move = np.linalg.norm(((nxt - X[:, None, :]) * pl["metric"])[..., pl["slow"]], axis=2) / pl["reach"]
        extra = None
        if self._reward_bonus_on():
            # reward_bonus: the optimistic plan's own frontier and bonus, as goal-less exploration's (the
            # known-way plans keep the support rule above): unsure only where the action is untried in its
            # context, and each pair is worth the visit bonus of its predicted next state on top of its reward.
            extra = (self._visit_bonus(flat[:, pl["slow"]]).reshape(shape),
                     ~local_known & (self._tries[leaves] < self.known_after))
        return (j, w), unsure, unsure_greedy, rew, done, move, extra

    def _plan(self, previous=None, sweeps: int = 400, tol: float = 1e-4) -> None:
        """Value iteration; warm-started from the previous plan's values (at the nearest old state)."""
        pl = self._planner
        reps = pl["reps"]
        leaves = self.tree.apply(reps)
        j, unsure_opt, unsure_greedy, rew, done, _, extra = self._successors(reps, leaves, episode=True)
        tries = self._tries[leaves]
        reward = self.mode == "reward"
        if reward:
            r_lo, r_hi = float(self._R[:self._n].min(initial=0.0)), float(self._R[:self._n].max(initial=0.0))
            rew = np.clip(rew, r_lo, r_hi)
            v_max = self.optimism * max(1.0, r_hi)
        else:
            rew = rew if self._bonus_on() else np.zeros_like(rew)  # _successors' visit bonus
            done = np.zeros_like(done)
            # with the bonus, a pair whose outcome is unknown is worth as much as novelty ever after
            v_max = self.optimism / (1.0 - self.gamma) if self._bonus_on() else self.optimism
        live = ~pl["terminal"]
        # With stay_pays off, a pair that leads back to its own representative is worth its reward alone:
        # where a reward comes only some of the times (PointMaze's goal moves from episode to episode,
        # unseen), value iteration counted pushing into a corner where it once paid as a retry every step
        # (p / (1 - gamma (1 - p)): 0.93 for p = 0.3), and greedy episodes pushed there to the horizon.
        cont = self._cont(j, np.arange(len(reps)))
        values = {}
        # Three plans: "explore" (optimistic), "exploit" (what training follows where it knows a way: a
        # context's model is trusted near the action's tries, and the outcomes it meets correct it) and
        # "safe" (the greedy policy, which learns nothing as it goes: also no step whose next state is
        # not among the states seen). One strict plan for both made training fall back to optimism so
        # often that PointMaze Medium seed 0 took 17.5k env steps instead of 6.7k.
        kinds = ("explore", "exploit", "safe") if self.support > 0 and self.safe_greedy else ("explore", "exploit")
        near = None
        if previous is not None and "v_explore" in previous:
            _, near = previous["kd"].query(reps * previous["metric"])
        for kind in kinds:
            optimistic = kind == "explore"
            if not optimistic and not reward:
                values[kind] = np.zeros(len(reps))
                continue
            unsure_kind = unsure_greedy if kind == "safe" else unsure_opt
            v = np.zeros(len(reps))
            # The plans of known ways start from zero (exploit_warm off): warm-started, a value that no way
            # supports any more decays by gamma per sweep, and the sweeps stop once no value moves by tol, so
            # such values stayed (about tol / (1 - gamma) after each plan, then one sweep less per plan) and
            # training took "a known way" from everywhere on them. Measured on PointMaze Medium seed 4 after
            # 8k transitions (session 9): 99.7% of the representatives had an exploit value > 0 (median
            # 2e-12, gamma^885), 1.5% from zero; training followed the 1e-12 values (ties: the last action)
            # round the start room at 5 m/s with no exploring for 150 episodes (92.3k env steps to 80%).
            if near is not None and (optimistic or self.exploit_warm):
                old = previous.get("v_" + kind, previous["v_exploit"])
                v = np.where(pl["terminal"], 0.0, old[near])
            rew_kind, v_max_kind = rew, v_max
            if optimistic and extra is not None:  # reward_bonus: the visit bonus, untried pairs as the frontier
                rew_kind, unsure_kind, v_max_kind = rew + extra[0], extra[1], self._bonus_v_max(v_max)
            values[kind] = self._iterate(v, j, unsure_kind, rew_kind, done, cont, tries, live, optimistic, v_max_kind,
                                         sweeps, tol)
        values.setdefault("safe", values["exploit"])
        pl["v_explore"], pl["v_exploit"], pl["v_safe"] = values["explore"], values["exploit"], values["safe"]
        pl["v_max"] = v_max
        pl["r_clip"] = (r_lo, r_hi) if reward else (0.0, 0.0)

    def _iterate(self, v, j, unsure, rew, done, cont, tries, live, optimistic, v_max, sweeps, tol,
                 trust: bool = False):
        """Value iteration from values v over the representatives (successors j, rewards, ends); trust: the
        greedy plan trusts the contexts' models of unsure pairs as without a support radius."""
        for _ in range(sweeps):
            q = rew + self.gamma * (1.0 - done) * (cont * v[j[0]]).sum(-1)
            # unsure pairs: worth v_max to the optimistic plan; with a support radius, nothing to the
            # greedy one (a way to the reward is known only where every step of it is). Without one
            # (support 0: the robot), the greedy plan trusts the contexts' models as before: there the
            # zero sent training back to optimism so often that the coloured U-maze took 2.7M env
            # steps / never on seeds 0 / 3 instead of 1.6M / 0.96M.
            q = np.where(unsure, v_max, q) if optimistic else \
                (np.where(unsure, 0.0, q) if self.support > 0 and not trust else q)
            if not optimistic:
                q = np.where(tries == 0, -1.0, q)  # never tried there: the greedy policy avoids it
            v_new = np.where(live, q.max(1), 0.0)
            delta = float(np.max(np.abs(v_new - v)))
            v = v_new
            if delta < tol:
                break
        return v

    def _bonus_on(self) -> bool:
        """Whether the goal-less plan values pairs by how often they were tried near (explore_bonus)."""
        return self.mode == "explore" and self.explore_bonus

    def _cont(self, j, own) -> np.ndarray:
        """(n, A, K) weight of each successor's value in a pair's: its interpolation weight, and with stay_pays
        off none for a successor that is the state's own representative own (n,) (the pair is worth its reward)."""
        idx, w = j
        if self.stay_pays or own is None:
            return w
        # (The own representative's share counts as a stay, worth nothing. Measured against deciding the stay by
        # the nearest successor alone and sharing the own one's weight out among the others, session 9: PointMaze
        # Medium seeds 0-4 15.2k env steps to 80% instead of 11.5k, UMaze greedy lower.) One effect: a step that
        # moves one representative's spacing leaves about a tenth of its value to that share, a stronger discount.
        return w * (idx != np.asarray(own)[:, None, None])

    def _reward_bonus_on(self) -> bool:
        """Whether reward mode's optimistic plan is goal-less exploration's bonus plus the rewards (reward_bonus)."""
        return self.mode == "reward" and self.reward_bonus

    def _bonus_v_max(self, v_max: float) -> float:
        """With reward_bonus, an untried pair is worth the bonus ever after on top of the optimistic reward."""
        return v_max + self.optimism / (1.0 - self.gamma)

    def _visit_bonus(self, flat_slow) -> np.ndarray:
        """Goal-less reward of arriving at each of these (metric, slow dims) predicted next states:
        optimism / (1 + kept states within a typical step of it)^explore_power: least visited, most worth."""
        pl = self._planner
        counts = pl["kd_visits"].query_ball_point(flat_slow, r=pl["reach"], return_length=True)
        return self.optimism / (1.0 + np.asarray(counts, np.float64)) ** self.explore_power

    def _greedy_arrival(self) -> bool:
        """Whether the greedy policy plans on its own rewards (greedy_reward "local" or "arrival")."""
        pl = self._planner
        return self.greedy_reward != "plan" and self.mode == "reward" and pl is not None \
            and (self.greedy_reward == "local" or pl.get("arrival") is not None)

    def _greedy_values(self, kind: str = "greedy", memory=None) -> np.ndarray:
        """The greedy policy's own values: "greedy" (greedy_reward "arrival": the exploit plan's rules,
        rewards and ends of where each step arrives) or "lenient" (greedy_fallback: the contexts' models
        trusted where no try is near, as without a support radius). Computed at the first greedy act on a
        plan (training never needs them), from zero (so a restored agent gets the same values). memory: (a tree of
        the greedy episode's arrivals without reward, its version): the values with greedy_memory, cached per version."""
        pl = self._planner
        key = "v_" + kind if memory is None else ("v_" + kind + "_memory", memory[1])
        v = pl.get(key)
        if v is None:
            reps = pl["reps"]
            leaves = self.tree.apply(reps)
            j, unsure_opt, unsure_greedy, rew, done, _, _ = self._successors(
                reps, leaves, greedy=self._greedy_arrival(), memory=None if memory is None else memory[0])
            rew = np.clip(rew, *pl["r_clip"])
            cont = self._cont(j, np.arange(len(reps)))
            v = self._iterate(np.zeros(len(reps)), j, unsure_greedy if self.safe_greedy else unsure_opt, rew, done,
                              cont, self._tries[leaves], ~pl["terminal"], False, pl["v_max"], 400, 1e-4,
                              trust=kind == "lenient")
            if memory is not None:
                pl.pop(pl.get("memory_key_" + kind), None)  # one memory version kept per kind
                pl["memory_key_" + kind] = key
            pl[key] = v
        return v

    def _greedy_falls_back(self) -> bool:
        """Whether the greedy policy, where its plan knows no way (every value <= 0), takes the lenient plan's."""
        return self.greedy_fallback and self.support > 0 and self.mode == "reward" and self._planner is not None

    def q_values(self, states, greedy: bool = False) -> np.ndarray:
        """(n, A) action values of states: one step of the local models, then the planned values."""
        X = self._check_states(states)
        if self._planner is None:
            return np.zeros((len(X), self.n_actions))
        if greedy and self._greedy_arrival():
            memory_step, memory_values = self._greedy_memory_now() if np.ndim(states) == 1 else (None, None)
            return self._q_from(self._step(X, greedy=True, memory=memory_step), "greedy", memory_values)
        return self._q_from(self._step(X), "safe" if greedy else "explore")

    def _step(self, X, greedy: bool = False, episode: bool = False, memory=None):
        """One step of the local models from states X (validated): what both q-values need (greedy: with
        the greedy plan's rewards, see greedy_reward; episode: training's, with episode_memory; memory: a tree of
        the greedy episode's arrivals without reward, greedy_memory)."""
        leaves = self.tree.apply(X)
        return (X, leaves) + self._successors(X, leaves, greedy=greedy, episode=episode, memory=memory)

    def _q_from(self, step, kind: str, memory=None) -> np.ndarray:
        """q-values of one plan: "explore" (optimistic), "exploit" (training's known ways) or "safe" (greedy)."""
        X, leaves, j, unsure_opt, unsure_greedy, rew, done, _, extra = step
        pl = self._planner
        tries = self._tries[leaves]
        v_max = pl["v_max"]
        if self.mode == "reward":
            rew = np.clip(rew, *pl["r_clip"])
            if kind == "explore" and extra is not None:  # reward_bonus
                rew, unsure_opt, v_max = rew + extra[0], extra[1], self._bonus_v_max(v_max)
        else:
            rew, done = np.zeros_like(rew), np.zeros_like(done)
            if kind == "explore" and self._bonus_on():
                rew = step[5]  # _successors' visit bonus
        v = self._greedy_values(kind, memory) if kind in ("greedy", "lenient") else pl["v_" + kind]
        if self.stay_pays:
            cont = self._cont(j, None)
        else:
            _, own = pl["kd"].query((X * pl["metric"]))
            cont = self._cont(j, own)
        q = rew + self.gamma * (1.0 - done) * (cont * v[j[0]]).sum(-1)
        if kind != "explore":
            if kind == "lenient":
                return np.where(tries == 0, -1.0, q)
            unsure = unsure_greedy if kind in ("safe", "greedy") and self.safe_greedy else unsure_opt
            return np.where(tries == 0, -1.0, np.where(unsure, 0.0, q) if self.support > 0 else q)
        return np.where(unsure_opt, v_max, q)

    def _greedy_q(self, X, fallback: bool = True) -> np.ndarray:
        """The greedy policy's q-values of states X (validated), with its lenient fallback where it knows no way."""
        arrival = self._greedy_arrival()
        step = self._step(X, greedy=arrival)
        q = self._q_from(step, "greedy" if arrival else "safe")
        if fallback and self._greedy_falls_back():
            lost = q.max(1) <= 0
            if lost.any():
                q = np.where(lost[:, None], self._q_from(step, "lenient"), q)
        return q

    # -- acting and learning ------------------------------------------------------------------
    def act(self, observation, greedy: bool = False):
        """Action for one state (int), or for a batch of states ((n,) int64). Among equally valued
        actions, those predicted to move the state come first (pushing against a wall ties with the
        way along it where one press from rest barely moves; keeping the push kept greedy episodes
        stuck at walls for their whole horizon); then ties keep the previous action (single stream),
        else go to the least-tried action, then at random."""
        X = self._check_states(observation)
        if self._planner is None:
            q = np.zeros((len(X), self.n_actions))
            leaves = self.tree.apply(X)
            moving = np.ones(q.shape, bool)
        else:
            # one step of the models (tree, neighbour queries) serves both values below
            arrival = greedy and self._greedy_arrival()
            memory_step, memory_values = self._greedy_memory_now() if arrival and np.ndim(observation) == 1 \
                else (None, None)
            step = self._step(X, greedy=arrival, episode=not greedy, memory=memory_step)
            leaves = step[1]
            moving = step[7] >= 0.25
            q = self._q_from(step, ("greedy" if arrival else "safe") if greedy else "explore", memory_values)
            if greedy and self._greedy_falls_back():
                # Where the greedy plan knows no way (no step of a way to the reward known from here), the
                # lenient plan's: the contexts' models trusted away from their tries. With the strict plan
                # alone, greedy episodes that left the known ways kept their last action to the horizon
                # (PointMaze UMaze seed 3, session 7: along the top wall, all values 0 or -1).
                lost = q.max(1) <= 0
                if lost.any():
                    q = np.where(lost[:, None], self._q_from(step, "lenient", memory_values), q)
            if not greedy and self.mode == "reward" and self._seen_reward:
                # Exploit where the model already knows a way to the reward from here; explore (the
                # optimistic values) only where it knows none. Where the plan is wrong, the outcomes it
                # meets replace the model's guesses (local outcomes win), and the plan changes.
                if self.train_known == "exploit":
                    q_exploit = self._q_from(step, "exploit")
                else:
                    q_exploit = self._greedy_q(X, self.train_known == "greedy")
                use = q_exploit.max(1) > 0
                q = np.where(use[:, None], q_exploit, q)
        tries = self._tries[leaves]
        if greedy and self._greedy_taken and np.ndim(observation) == 1 and self._planner is not None:
            # greedy_memory: an action this greedy episode already took from about this state (within half a typical
            # step, fast dims included: a revisit, not the next press of a ball speeding up) comes after every action
            # it did not: the greedy policy learns nothing, so the same choice there repeats the same loop (PointMaze
            # Medium seed 7, session 12: greedy episodes pushed at rest into a corner to the horizon, where the lenient
            # plan's model went through the wall; seed 5: a cycle of 6 actions at rest against a wall by the goal).
            pl = self._planner
            taken = np.asarray([t[0] for t in self._greedy_taken])
            acts = np.asarray([t[1] for t in self._greedy_taken])
            near = np.linalg.norm((taken - X[0]) * pl["metric"], axis=1) <= 0.5 * pl["reach"]
            q = q - 3.0 * np.bincount(acts[near], minlength=self.n_actions)[None]
        best = q >= q.max(1, keepdims=True) - 1e-9
        preferred = best & moving if self.prefer_moving else best
        best = np.where(preferred.any(1, keepdims=True), preferred, best)
        if np.ndim(observation) == 2:
            noise = 0.0 if greedy else 1e-9 * self.rng.random(q.shape)
            return np.where(best, -1e-6 * tries + noise, -np.inf).argmax(1).astype(np.int64)
        best, tries = np.flatnonzero(best[0]), tries[0]
        last = self._last_greedy if greedy else self._last_action
        if last in best:
            choice = int(last)
        else:
            least = best[tries[best] == tries[best].min()]
            choice = int(least[0]) if greedy else int(least[self.rng.integers(len(least))])
        if greedy:
            self._last_greedy = choice  # the greedy policy's own memory: evaluating it leaves training as it was
            # the reward this step is expected to bring (greedy_memory: a miss recomputes the greedy values)
            self._greedy_expected = float(step[5][0, choice]) if self._planner is not None else 0.0
        else:
            self._last_action = choice
        return choice

    def observe_greedy(self, observation, action, reward, next_observation, terminated, truncated: bool = False) -> None:
        """What a step of the greedy policy (act(greedy=True)) brought, for its episode memory alone (greedy_memory;
        nothing is learnt, the contexts and plans stay as they are). Within a greedy episode, the greedy policy then
        expects no reward (and no end) where a step of this episode arrived without one (within greedy_memory typical
        steps), as training does with episode_memory; where a step it expected a reward of paid nothing, its values are
        recomputed with that memory, so that it does not come back to the same place and the same choice (PointMaze
        Medium seed 5, session 11: greedy episodes cycled at rest against a wall next to the goal to the horizon,
        where nearby outcomes had paid). And an action it already took from about this state in this episode (within
        half a typical step, fast dims included) comes after every action it did not take there, so that a loop at
        rest is left (Medium seed 7: pushes into a corner to the horizon). The episode's end (terminated or truncated)
        forgets it. Single stream only: an agent that is never told its greedy steps (the services) acts as without it."""
        if np.ndim(next_observation) != 1:
            raise ValueError(f"next_observation must be one state of {self.observation_dim} dimensions, "
                             f"got shape {np.shape(next_observation)}")
        s2 = self._check_states(next_observation)[0]
        self._check_action(action)
        r = float(reward)
        if not math.isfinite(r):
            raise ValueError(f"reward must be finite, got {reward!r}")
        if terminated or truncated:
            self._forget_greedy_episode()
            self._last_greedy = -1
            return
        if self.greedy_memory <= 0 or self._planner is None:
            return
        self._greedy_taken.append((self._check_states(observation)[0], int(action)))
        if r != 0:
            return
        pl = self._planner
        self._greedy_arrivals.append(s2)
        self._greedy_kd = None
        self._greedy_since += 1
        # The values are recomputed with the memory where a reward expected of this step did not come (at once), and
        # every surprise_replan_every steps while the episode passes where rewards or ends were seen (the values
        # that lead there may lead to a place this episode already passed without one).
        near = False
        if pl.get("kd_event") is not None:
            gap, _ = pl["kd_event"].query((s2 * pl["metric"])[pl["slow"]], distance_upper_bound=self.greedy_memory * pl["reach"])
            near = bool(np.isfinite(gap))
        if self._greedy_expected > 0 or (near and self._greedy_since >= self.surprise_replan_every):
            self._greedy_misses += 1
            self._greedy_since = 0
            self._greedy_values_kd = self._greedy_memory_now()[0]

    def _forget_greedy_episode(self) -> None:
        """greedy_memory's state, as at a greedy episode's start: the episode's arrivals without reward
        (observe_greedy) and their tree, how many rewards it expected and missed (its values are recomputed
        with the memory at each miss) and the tree they were computed with, steps since, the reward it
        expects now, and the (state, action) of its steps."""
        self._greedy_arrivals: list = []
        self._greedy_misses = 0
        self._greedy_kd = None
        self._greedy_expected = 0.0
        self._greedy_values_kd = None
        self._greedy_since = 0
        self._greedy_taken: list = []

    def _greedy_memory_now(self):
        """(tree of the greedy episode's arrivals without reward (metric, slow dims), (the tree at its last missed
        reward, the number of misses) for its values), each None where there is none (greedy_memory)."""
        if self.greedy_memory <= 0 or not self._greedy_arrivals or self._planner is None:
            return None, None
        from scipy.spatial import cKDTree

        pl = self._planner
        if self._greedy_kd is None or self._greedy_kd[0] is not pl:
            pts = (np.asarray(self._greedy_arrivals) * pl["metric"])[:, pl["slow"]]
            self._greedy_kd = (pl, cKDTree(pts))
        values = None
        if self._greedy_misses and self._greedy_values_kd is not None:
            values = (self._greedy_values_kd, self._greedy_misses)
        return self._greedy_kd[1], values

    def observe(self, observation, action, reward, next_observation, terminated, truncated: bool = False) -> None:
        """Learn from one transition (validated first; a bad one raises ValueError and changes nothing)."""
        for name, value in (("observation", observation), ("next_observation", next_observation)):
            if np.ndim(value) != 1:
                raise ValueError(f"{name} must be one state of {self.observation_dim} dimensions, "
                                 f"got shape {np.shape(value)}")
        s = self._check_states(observation)[0]
        s2 = self._check_states(next_observation)[0]
        a = self._check_action(action)
        r = float(reward)
        if not math.isfinite(r):
            raise ValueError(f"reward must be finite, got {reward!r}")
        surprised = False
        if self.surprise > 0 and self._planner is not None:
            # Did the plan expect this outcome? Where it did not (a typical step or more off), the plan
            # is rebuilt at once instead of up to replan_every transitions later: a wrong "known way"
            # (the ball stopped by a wall the plan had it pass) was otherwise repeated up to 25 times.
            pl = self._planner
            pred = self._predict_with_outcomes(s[None], self.tree.apply(s[None]))
            expected = pred[0][0, a]
            miss = np.linalg.norm(((expected - s2) * pl["metric"])[pl["slow"]]) / pl["reach"]
            surprised = miss > self.surprise
            # episode_memory: a reward expected here and missed rebuilds the plan soon too
            surprised |= self.episode_memory > 0 and r == 0 and not terminated and float(pred[1][0, a]) > 0
        self._append(s, a, r, s2, bool(terminated))
        ended = terminated or truncated
        if ended:
            self._last_action = -1
        self._tries[self.tree.apply_one(s), a] += 1
        remembered = self._planner is not None and self._planner.get("kd_episode") is not None
        if ended:
            self._episode_start = self._n
        planned = self._planned_at
        self._after_new(r != 0, surprised)
        if ended and remembered and self._planned_at == planned:
            self._build_planner()  # the next episode's plans without this one's memory

    def _after_new(self, rewarded: bool, surprised: bool = False) -> None:
        first_reward = rewarded and not self._seen_reward and self.mode == "reward"
        self._seen_reward |= rewarded
        if first_reward or self._n - self._fitted_at >= max(self.refit_min, self.refit_growth * self._fitted_at):
            self.refit()
        elif self._n - self._planned_at >= (self.surprise_replan_every if surprised else self.replan_every):
            self._build_planner()  # same contexts, the newest outcomes

    def _append(self, s, a, r, s2, done) -> None:
        if self._n == len(self._A):
            if self._n >= self.max_transitions:  # full: thin the older half (every other one goes)
                keep = np.r_[np.arange(0, self._n // 2, 2), np.arange(self._n // 2, self._n)]
                for name in ("_S", "_S2", "_A", "_R", "_D"):
                    arr = getattr(self, name)
                    arr[:len(keep)] = arr[keep]
                self._n = len(keep)
                self._fitted_at = min(self._fitted_at, self._n)
                self._episode_start = self._n
            else:
                grow = min(2 * len(self._A), self.max_transitions)
                for name in ("_S", "_S2", "_A", "_R", "_D"):
                    arr = getattr(self, name)
                    new = np.zeros((grow,) + arr.shape[1:], arr.dtype)
                    new[:self._n] = arr[:self._n]
                    setattr(self, name, new)
        i = self._n
        self._S[i], self._A[i], self._R[i], self._S2[i], self._D[i] = s, a, r, s2, done
        self._n += 1

    def observe_batch(self, states, actions, next_states, rewards, done) -> int:
        """Many transitions at once (all validated first; a bad batch raises ValueError, nothing kept)."""
        S = self._check_states(states)
        S2 = self._check_states(next_states)
        A = np.asarray(actions)
        R = np.asarray(rewards, np.float64).reshape(-1)
        D = np.asarray(done).reshape(-1)
        n = len(S)
        if len(S2) != n or A.shape != (n,) or len(R) != n or len(D) != n:
            raise ValueError("states, actions, next_states, rewards and done must have one row per transition")
        if n and (not np.issubdtype(A.dtype, np.integer) or A.min() < 0 or A.max() >= self.n_actions):
            raise ValueError(f"actions must be ints in [0, {self.n_actions})")
        if not np.all(np.isfinite(R)):
            raise ValueError("rewards must be finite")
        for i in range(n):
            self._append(S[i], int(A[i]), float(R[i]), S2[i], bool(D[i]))
        self._episode_start = self._n  # batches (many streams): no episode memory
        if n:
            np.add.at(self._tries, (self.tree.apply(S), A.astype(np.int64)), 1.0)
            self._after_new(bool(np.any(R != 0)))
        return n

    # -- snapshot / restore --------------------------------------------------------------------
    _PARAMS = ("mode", "gamma", "known_after", "reward_epsilon", "max_contexts", "min_context_size", "min_gain",
               "refit_growth", "refit_min", "replan_every", "max_states", "max_transitions", "cut_dims", "slow_factor", "slow_rule", "slow_explained",
               "fast_weight", "optimism", "local_neighbours", "novelty", "support", "cut_rule", "cut_ties", "prefer_moving", "reward_model",
               "stay_pays", "frontier", "safe_greedy", "surprise", "surprise_replan_every", "reward_prior",
               "greedy_reward", "greedy_prior", "greedy_fallback", "explore_bonus", "explore_power",
               "exploit_warm", "reward_bonus", "successors", "train_known", "episode_memory", "greedy_memory", "state_dims", "planner_metric", "seed")

    def snapshot(self) -> bytes:
        """Bytes (msgpack, format tag + sha256) holding the parameters, the kept transitions, the
        fitted contexts and the tries, so that restore() acts exactly as this agent does now."""
        import msgpack

        n = self._n

        def arr(a):
            a = np.ascontiguousarray(a)
            return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}

        tree = self.tree.to_arrays()
        body = {
            "params": {k: getattr(self, k) for k in self._PARAMS},
            "low": arr(self.observation_low), "high": arr(self.observation_high), "n_actions": self.n_actions,
            "epsilon": arr(self.epsilon),
            "transitions": {k: arr(getattr(self, k)[:n]) for k in ("_S", "_S2", "_A", "_R", "_D")},
            "fitted_at": self._fitted_at, "seen_reward": self._seen_reward, "episode_start": self._episode_start,
            "tree": {k: arr(v) for k, v in tree.items()},
            "cut_dims_": self.tree.cut_dims_, "z_weight_": None if self.tree.z_weight_ is None else arr(self.tree.z_weight_),
            "slow": None if getattr(self, "_slow", None) is None else arr(self._slow),
            "tries": arr(self._tries), "last": [self._last_action, self._last_greedy],
            "planned_at": self._planned_at,
            "plan": None if self._planner is None else {
                "v_explore": arr(self._planner["v_explore"]), "v_exploit": arr(self._planner["v_exploit"]),
                "v_safe": arr(self._planner["v_safe"]),
                "v_max": self._planner["v_max"], "r_clip": list(self._planner["r_clip"])},
            "rng": json.dumps(self.rng.bit_generator.state),  # 128-bit ints: msgpack has 64
        }
        payload = msgpack.packb(body, use_bin_type=True)
        return msgpack.packb({"format": SNAPSHOT_FORMAT, "sha256": hashlib.sha256(payload).hexdigest(),
                              "body": payload}, use_bin_type=True)

    @classmethod
    def restore(cls, blob: bytes) -> "ClassAgent":
        import msgpack
        from gymnasium import spaces

        try:
            outer = msgpack.unpackb(blob, raw=False)
        except Exception as exc:  # noqa: BLE001  (msgpack raises several types on foreign bytes)
            raise ValueError(f"not a {SNAPSHOT_FORMAT} snapshot: {exc}") from None
        if not isinstance(outer, dict) or outer.get("format") != SNAPSHOT_FORMAT or "body" not in outer:
            raise ValueError(f"not a {SNAPSHOT_FORMAT} snapshot")
        if not isinstance(outer["body"], bytes) or hashlib.sha256(outer["body"]).hexdigest() != outer.get("sha256"):
            raise ValueError("snapshot checksum mismatch (corrupt bytes)")
        body = msgpack.unpackb(outer["body"], raw=False)

        def arr(d):
            return np.frombuffer(d["data"], dtype=np.dtype(d["dtype"])).reshape(d["shape"]).copy()

        body["params"].setdefault("reward_prior", 0.0)  # snapshots from before the setting averaged plainly
        body["params"].setdefault("greedy_reward", "plan")
        body["params"].setdefault("greedy_fallback", False)
        body["params"].setdefault("greedy_prior", 0.0)
        body["params"].setdefault("slow_rule", "ratio")  # snapshots from before the rule: its refits as before
        body["params"].setdefault("cut_ties", "gap")
        body["params"].setdefault("explore_bonus", False)
        body["params"].setdefault("exploit_warm", True)  # snapshots from before: every plan warm-started
        body["params"].setdefault("reward_bonus", False)
        body["params"].setdefault("successors", 1)
        body["params"].setdefault("train_known", "exploit")
        body["params"].setdefault("episode_memory", 0.0)
        body["params"].setdefault("greedy_memory", 0.0)
        agent = cls(spaces.Box(arr(body["low"]), arr(body["high"]), dtype=np.float64),
                    spaces.Discrete(body["n_actions"]), epsilon=arr(body["epsilon"]), **body["params"])
        tr = {k: arr(v) for k, v in body["transitions"].items()}
        n = len(tr["_A"])
        cap = max(1024, n)
        for name, values in tr.items():
            full = np.zeros((cap,) + values.shape[1:], values.dtype)
            full[:n] = values
            setattr(agent, name, full)
        agent._n = n
        agent._fitted_at = int(body["fitted_at"])
        agent._episode_start = int(body.get("episode_start", n))
        agent._seen_reward = bool(body["seen_reward"])
        agent.tree = ContextTree.from_arrays({k: arr(v) for k, v in body["tree"].items()},
                                             n_actions=agent.n_actions, min_leaf=agent.min_context_size,
                                             max_leaves=agent.max_contexts, min_gain=agent.min_gain,
                                             cut_rule=agent.cut_rule, ties=agent.cut_ties)
        agent.tree.cut_dims_ = body["cut_dims_"]
        agent.tree.z_weight_ = None if body["z_weight_"] is None else arr(body["z_weight_"])
        agent._slow = None if body["slow"] is None else arr(body["slow"])
        agent._tries = arr(body["tries"])
        if body["plan"] is not None:  # the plan as it was: its transitions, contexts and values
            plan = body["plan"]
            agent._build_planner(int(body["planned_at"]), {
                "v_explore": arr(plan["v_explore"]), "v_exploit": arr(plan["v_exploit"]),
                "v_safe": arr(plan["v_safe"] if "v_safe" in plan else plan["v_exploit"]),
                "v_max": float(plan["v_max"]), "r_clip": tuple(plan["r_clip"])})
        agent._last_action, agent._last_greedy = body["last"]
        agent.rng.bit_generator.state = json.loads(body["rng"])
        return agent


# ---------------------------------------------------------------------------------------------
class ClassPolicy:
    """ClassAgent in the policy service's shape (services/policy_service.py's Policy protocol).

    The service knows only the number of actions when it builds a policy, so the agent is created
    at the first batch it observes (observation dims from that batch, unbounded Box). The shared
    context map is kept for its version only: the agent decomposes its own transitions.

    act() never waits for observe(): observe() learns on the agent under a lock and, once its contexts
    and plan are rebuilt, publishes a shallow copy of it; act() answers from the last published copy
    (a refit builds a new tree and plan instead of changing the published ones).

        PolicyService(session, map_name, policy_factory=lambda n: ClassPolicy(n, seed=seed))
    """

    name = "class-agent"
    thread_safe = True  # act reads the published copy; observe, load_state and state_bytes take the lock
    plans_on_observe = True  # each observed batch rebuilds the plan: the service lets act wait for it

    def __init__(self, n_actions: int, seed: int = 0, **agent_kwargs):
        if int(n_actions) < 1:
            raise ValueError("n_actions must be >= 1")
        self.n_actions = int(n_actions)
        self.seed = seed
        self.agent_kwargs = agent_kwargs
        # The agent is built at the first batch; settings are checked now, on a stand-in of as many
        # observation dims as state_dims needs, so that a bad one fails at start.
        dims = agent_kwargs.get("state_dims")
        need = 1 + max(dims) if isinstance(dims, (list, tuple)) and dims and all(
            isinstance(j, (int, np.integer)) and j >= 0 for j in dims) else 1
        from gymnasium import spaces

        ClassAgent(spaces.Box(-np.inf, np.inf, (need,), np.float64), spaces.Discrete(self.n_actions), seed=seed,
                   **agent_kwargs)
        self.agent: ClassAgent | None = None
        self._acting: ClassAgent | None = None
        self._lock = threading.Lock()
        self._map_version = 0
        self.observed = 0
        self.busy = False  # observe() is learning (tests and status read it)

    # The agent decomposes its own transitions: of the shared map it keeps the version alone, and
    # tells the service so (no replica of the map's contexts held or fetched for it).
    uses_map_contexts = False

    @property
    def map_version(self) -> int:
        return self._map_version

    def set_map(self, context_map) -> None:
        self._map_version = int(getattr(context_map, "version", 0))

    def set_map_version(self, version: int) -> None:
        self._map_version = int(version)

    def _ensure(self, d: int) -> ClassAgent:
        if self.agent is None:
            from gymnasium import spaces

            self.agent = ClassAgent(spaces.Box(-np.inf, np.inf, (d,), np.float64), spaces.Discrete(self.n_actions),
                                    seed=self.seed, **self.agent_kwargs)
        elif self.agent.observation_dim != d:
            raise ValueError(f"states have {d} dimensions, the agent {self.agent.observation_dim}")
        return self.agent

    def _publish(self, agent: ClassAgent) -> None:
        # Shallow: the copy shares the arrays the learner only appends to, and holds on to the tree
        # and plan of this moment, which the learner replaces (never edits) when it refits or replans.
        # Between refits both share the tries table, which observe() only counts up.
        self._acting = copy.copy(agent)

    def observe(self, states, actions, next_states, rewards, done) -> None:
        states = np.atleast_2d(np.asarray(states, np.float64))
        with self._lock:
            agent = self._ensure(states.shape[1])
            self.busy = True
            try:
                planned = agent._planned_at
                self.observed += agent.observe_batch(states, actions, next_states, rewards, done)
            finally:
                self.busy = False
            if self._acting is None or agent._planned_at != planned:
                self._publish(agent)

    def act(self, states, mode: str = "explore") -> np.ndarray:
        if mode not in ("explore", "exploit"):
            raise ValueError(f"mode must be 'explore' or 'exploit', got {mode!r}")
        states = np.atleast_2d(np.asarray(states, np.float64))
        acting = self._acting
        if acting is None:
            return np.random.default_rng(self.seed).integers(self.n_actions, size=len(states)).astype(np.int64)
        return acting.act(states, greedy=(mode == "exploit"))

    def replan(self) -> None:
        pass  # observe() replans as it learns

    def state_bytes(self) -> bytes:
        with self._lock:
            return self.agent.snapshot() if self.agent is not None else b""

    def load_state(self, data: bytes) -> None:
        if data:
            agent = ClassAgent.restore(data)
            if agent.n_actions != self.n_actions:
                raise ValueError(f"checkpoint has {agent.n_actions} actions, the map {self.n_actions}")
            with self._lock:
                self.agent = agent
                self._publish(agent)
