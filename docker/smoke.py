"""The image's smoke check, run by a RUN step of docker/Dockerfile's ``smoke`` stage (inside the build).

Starts ``dynamem serve builtin`` on a free loopback port, waits until it answers its meta, then one episode
through the thin client (begin, 6 steps through ActionChunkBroker(replan=5): 2 queries, end) and stops the
server. Exit code 0 only when every reply had the expected shape.
"""

import sys
import time

import numpy as np
from dynamem.client import ActionChunkBroker, PolicyClient
from dynamem.client.launch import ServerProcess
from dynamem.protocol.transport import ZenohOptions


def main() -> int:
    t0 = time.perf_counter()
    with ServerProcess("builtin") as sp:
        client = PolicyClient(sp.name, namespace=sp.namespace, timeout_s=20.0, discover_timeout_s=20.0,
                              zenoh=ZenohOptions(mode="client", connect=(sp.endpoint,)))
        try:
            broker = ActionChunkBroker(client, replan=5)
            broker.begin(task="smoke", seed=0)
            obs = {"observation/state": np.ones(8, np.float32)}
            for _ in range(6):
                action = broker.step(obs)
                assert action.shape == (7,), action.shape
            assert broker.queries == 2, broker.queries
            ended = broker.end()
            assert ended["steps"] == 2, ended
            policy = client.get_server_metadata()["policy"]
        finally:
            client.close()
    print(f"smoke: dynamem serve builtin on {sp.endpoint} answered policy {policy!r}, 2 act round trips, "
          f"{time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
