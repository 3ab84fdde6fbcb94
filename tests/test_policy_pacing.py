"""The policy service answers an act query that arrives while it learns only once that batch is
learned (bounded by act_max_wait), so workers do not run ahead of the plan (real router and map
processes on 127.0.0.1; the policy service in this process, with a policy whose learning the test
holds on a gate). No assertion is about time: only about what happened before what."""
import threading
import time

import numpy as np
import pytest

from classmap.schemas import MapKeys
from classmap.services.policy_service import PLAN_MAX_CPU, PolicyService
from classmap.services.up import free_endpoint
from classmap.sim_worker.client import MapClient, open_session
from test_services import healthy, start, stop, worker_space
from waiting import wait_until


class GatedPolicy:
    """Learns (observe) only when the test opens the gate; acts at once."""

    thread_safe = True
    plans_on_observe = True
    n_actions = 8
    map_version = 1

    def __init__(self):
        self.entered, self.gate, self.observed = threading.Event(), threading.Event(), 0

    def set_map(self, context_map):
        pass

    def observe(self, states, actions, next_states, rewards, done):
        self.entered.set()
        assert self.gate.wait(60)
        self.observed += len(actions)

    def act(self, states, mode="explore"):
        return np.zeros(len(states), np.int64)

    def replan(self):
        pass


@pytest.fixture(scope="module")
def map_service(tmp_path_factory):
    logs = str(tmp_path_factory.mktemp("logs"))
    endpoint = free_endpoint()
    keys = MapKeys("pace")
    procs = [start("router", "--listen", endpoint, "--map", "pace", log_dir=logs)]
    session = open_session(endpoint)
    wait_until(lambda: healthy(session, keys, "router"), 30, "router")
    procs.append(start("map", "--connect", endpoint, "--map", "pace", log_dir=logs))
    wait_until(lambda: healthy(session, keys, "map"), 60, "map service")
    declarer = MapClient(session, "pace", "declarer", liveliness=False)
    declarer.declare_space(worker_space("pace", "declarer"), timeout=30)
    declarer.close()
    yield session
    session.close()
    for proc in reversed(procs):
        stop(proc)


@pytest.mark.parametrize("max_wait", [60.0, 0.0])
def test_act_waits_for_the_batch_being_learned(map_service, max_wait):
    session = map_service
    policy = GatedPolicy()
    service = PolicyService(session, "pace", name=f"pace-{int(max_wait)}", policy_factory=lambda n: policy,
                            act_max_wait=max_wait)
    worker = MapClient(session, "pace", f"w{int(max_wait)}", act_timeout_s=90.0, liveliness=False)
    try:
        wait_until(service.idle, 60, "the policy service idle")
        rng = np.random.default_rng(0)
        s = rng.uniform(-1, 1, (64, 4))
        # idle, a thread-safe policy that plans as it observes is answered in the callback
        assert worker.act(s[:4]).shape == (4,)
        assert service.acts_inline == 1 and service.act_waits == 0
        worker.send(s, rng.integers(0, 8, 64), s, np.zeros(64), np.zeros(64, bool))
        assert policy.entered.wait(60), "the policy never started learning from the batch"
        answered = {}

        def ask():
            actions = worker.act(s[:4])
            answered["gate_open"] = policy.gate.is_set()
            answered["actions"] = actions

        asker = threading.Thread(target=ask)
        asker.start()
        if max_wait == 0:
            asker.join(60)  # answers while the batch is still being learned
            policy.gate.set()
        else:
            wait_until(lambda: service.waiting_acts == 1, 60, "the act query waiting for the batch")
            policy.gate.set()
            asker.join(60)
        assert not asker.is_alive()
        assert answered["actions"] is not None and answered["actions"].shape == (4,)
        assert answered["gate_open"] is (max_wait > 0)
        assert service.act_waits == (1 if max_wait > 0 else 0)
        # while it learns: waited for in the act thread, or (max_wait 0: no waiting) in the callback
        assert service.acts_inline == (1 if max_wait > 0 else 2)
        wait_until(lambda: policy.observed == 64, 30, "the batch learned")
    finally:
        policy.gate.set()
        service.close()  # (its act queryable would answer the next test's queries)
        worker.close()
    with pytest.raises(ValueError, match="act_max_wait"):
        PolicyService(session, "pace", name="bad", act_max_wait=-1.0)


class BusyPolicy(GatedPolicy):
    """Spends ~20 ms of its thread's CPU learning each batch (once the test opens the gate); its acts
    do not wait for what it learns (the count policy's kind, which the CPU share applies to)."""

    plans_on_observe = False

    def observe(self, states, actions, next_states, rewards, done):
        self.entered.set()
        assert self.gate.wait(60)
        t0 = time.thread_time()
        while time.thread_time() - t0 < 0.02:
            pass
        self.observed += len(actions)


def test_observing_takes_at_most_its_share_of_a_core(map_service, monkeypatch):
    """observe_max_cpu 0.01: after a batch that took 20 ms of CPU the next ~2 s of batches are skipped
    (and counted as skipped, from their msgpack alone: never validated), so the act queries keep the
    GIL 99 % of the time."""
    import classmap.schemas as schemas

    validated = []
    real_decode = schemas.decode

    def counting_decode(data, expected=None):
        if expected is schemas.TransitionBatch:
            validated.append(1)
        return real_decode(data, expected)

    monkeypatch.setattr(schemas, "decode", counting_decode)  # what the observe loop imports
    session = map_service
    policy = BusyPolicy()
    service = PolicyService(session, "pace", name="cpu-share", policy_factory=lambda n: policy,
                            observe_max_cpu=0.01)
    worker = MapClient(session, "pace", "cpu-share", liveliness=False)
    try:
        wait_until(lambda: service.policy is not None, 60, "the policy service's policy")
        rng = np.random.default_rng(1)
        s = rng.uniform(-1, 1, (64, 4))
        batch = (s, rng.integers(0, 8, 64), s, np.zeros(64), np.zeros(64, bool))
        worker.send(*batch)
        assert policy.entered.wait(60), "the policy never started learning from the batch"
        for _ in range(5):  # queued behind the batch being learned
            worker.send(*batch)
        assert worker.flush(60)  # the map has them all (the policy's subscription got them too)
        policy.gate.set()
        wait_until(lambda: policy.observed + service.skipped >= 6 * 64, 60, "every batch learned or skipped")
        assert policy.observed >= 64
        assert service.skipped_for_cpu >= 64 and service.skipped_for_cpu == service.skipped
        assert policy.observed + service.skipped == 6 * 64
        assert len(validated) == policy.observed // 64  # only the batches learned from were decoded
    finally:
        policy.gate.set()
        service.close()  # (its act queryable would answer the next test's queries)
        worker.close()
    for bad in (0.0, 1.5, -1):
        with pytest.raises(ValueError, match="observe_max_cpu"):
            PolicyService(session, "pace", name="bad", observe_max_cpu=bad)


class BusyPlanner(GatedPolicy):
    """Each replan spends 0.1 s of its thread's CPU (a count policy's value iteration over many
    signatures, which the plan thread runs on its timer)."""

    plans_on_observe = False

    def __init__(self):
        super().__init__()
        self.replans = []  # (monotonic time at its start, thread CPU it took)

    def replan(self):
        t0, c0 = time.monotonic(), time.thread_time()
        while time.thread_time() - c0 < 0.1:
            pass
        self.replans.append((t0, time.thread_time() - c0))


def test_planning_takes_at_most_its_share_of_a_core(map_service):
    """A replan that took c seconds of CPU is followed by c (1/PLAN_MAX_CPU - 1) seconds without one,
    so two replans start at least c / PLAN_MAX_CPU apart (0.5 s here; without the share, 0.2 s plus the
    replan's own time). Only a lower bound: a slow machine makes the gaps longer, never shorter."""
    policy = BusyPlanner()
    service = PolicyService(map_service, "pace", name="plan-share", policy_factory=lambda n: policy)
    try:
        wait_until(lambda: len(policy.replans) >= 4, 60, "four replans")
    finally:
        service.close()
    starts = policy.replans[:4]
    for (t0, cpu), (t1, _) in zip(starts, starts[1:]):
        assert t1 - t0 >= cpu / PLAN_MAX_CPU - 1e-3


class LockedGatedPolicy(GatedPolicy):
    """GatedPolicy whose calls the service serialises (not thread-safe, as the class policy)."""

    thread_safe = False


def test_a_policy_that_is_not_thread_safe_is_answered_in_the_callback_only_when_free(map_service):
    """Idle, its act is answered without the hand-off to the act thread; while it learns from a batch
    (the service holds it), an act query goes to the act thread and is answered once the batch is
    learned, as before."""
    session = map_service
    policy = LockedGatedPolicy()
    service = PolicyService(session, "pace", name="locked", policy_factory=lambda n: policy, act_max_wait=60.0)
    worker = MapClient(session, "pace", "locked", act_timeout_s=90.0, liveliness=False)
    try:
        rng = np.random.default_rng(2)
        s = rng.uniform(-1, 1, (64, 4))
        # Idle (no replica being installed, nothing learned, the lock free), its act is answered in the
        # callback. The plan thread takes the lock a moment every 0.2 s, so an act may still find it
        # held: asked again (each time once the service is idle) until one is answered in the callback;
        # one that is not goes to the act thread (answered there at once: nothing to wait for).
        for asked in range(1, 11):
            wait_until(service.idle, 60, "the policy service idle")
            assert worker.act(s[:4]).shape == (4,)
            if service.acts_inline:
                break
        assert service.acts_inline == 1 and service.act_waits == 0 and service.acts == asked
        worker.send(s, rng.integers(0, 8, 64), s, np.zeros(64), np.zeros(64, bool))
        assert policy.entered.wait(60), "the policy never started learning from the batch"
        answered = {}

        def ask():
            actions = worker.act(s[:4])
            answered["gate_open"] = policy.gate.is_set()
            answered["actions"] = actions

        asker = threading.Thread(target=ask)
        asker.start()
        wait_until(lambda: service.waiting_acts == 1, 60, "the act query waiting for the batch")
        policy.gate.set()
        asker.join(60)
        assert not asker.is_alive() and answered["gate_open"] is True
        assert answered["actions"].shape == (4,)
        assert service.acts_inline == 1 and service.act_waits == 1 and service.acts == asked + 1
    finally:
        policy.gate.set()
        service.close()  # (its act queryable would answer the next test's queries)
        worker.close()
