"""A policy that learns from the transitions alone (`uses_map_contexts = False`, as ClassPolicy)
gets one replica of the map (for its space) and then only the new versions, so the policy service
holds no copy of the map's contexts for it (real router and map processes on 127.0.0.1; the policy
service in this process)."""
import numpy as np

from classmap.core.agent import ClassPolicy
from classmap.services.policy_service import PolicyService
from classmap.sim_worker.client import MapClient
from test_policy_pacing import map_service  # noqa: F401 - the router + map fixture
from waiting import wait_until


class VersionOnlyPolicy:
    thread_safe = True
    uses_map_contexts = False
    n_actions = 8

    def __init__(self):
        self.replicas, self.versions = [], []

    @property
    def map_version(self):
        return self.versions[-1] if self.versions else (self.replicas[-1].version if self.replicas else 0)

    def set_map(self, context_map):
        self.replicas.append(context_map)

    def set_map_version(self, version):
        self.versions.append(version)

    def observe(self, states, actions, next_states, rewards, done):
        pass

    def act(self, states, mode="explore"):
        return np.zeros(len(states), np.int64)

    def replan(self):
        pass


def test_version_only_policy_gets_versions_not_replicas(map_service):  # noqa: F811
    session = map_service
    policy = VersionOnlyPolicy()
    service = PolicyService(session, "pace", name="version-only", policy_factory=lambda n: policy)
    worker = MapClient(session, "pace", "wv", liveliness=False)
    try:
        wait_until(lambda: service.policy is not None, 60, "the policy service's policy")
        start = service.map_version
        rng = np.random.default_rng(1)
        # two rounds of new points, each followed by the map's refit and a new version
        for round_ in range(2):
            s = rng.uniform(-1, 1, (512, 4)) + 3 * round_
            worker.send(s, rng.integers(0, 8, 512), s + 0.1, np.zeros(512), np.zeros(512, bool))
            seen = service.map_version
            wait_until(lambda: service.map_version > seen, 90, f"map version after round {round_}")
        assert service.map_version > start
        assert len(policy.replicas) == 1  # the first one only, for the space
        assert policy.versions and policy.versions == sorted(policy.versions)
        assert policy.map_version == service.map_version
    finally:
        service.stop.set()
        worker.close()


def test_class_policy_keeps_the_version_of_the_map_only():
    policy = ClassPolicy(4)
    assert policy.uses_map_contexts is False and policy.map_version == 0

    class Replica:
        version = 7

    replica = Replica()
    policy.set_map(replica)
    assert policy.map_version == 7 and not any(v is replica for v in vars(policy).values())
    policy.set_map_version(9)
    assert policy.map_version == 9
