"""The zenoh client side of the protocol: `classmap.schemas.client`, under its first name.

The code lives in `classmap.schemas.client` so that a process that needs only the
protocol (the services, the benchmarks, a robot) imports neither Gymnasium nor
MuJoCo, which this package's `__init__` imports; the names stay importable here.
"""
from classmap.schemas.client import (  # noqa: F401 - re-exports
    ENV_PASSWORD,
    ENV_PASSWORD_FILE,
    ENV_ROOT_CA,
    ENV_USER,
    MapClient,
    RemoteError,
    credentials_from_env,
    open_session,
    query,
    zenoh_config,
)
