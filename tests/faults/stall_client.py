"""A Zenoh client that subscribes to ``NAMESPACE/**`` and sleeps in its callback.

``python -m tests.faults.stall_client ENDPOINT NAMESPACE SLEEP_S`` connects as a client,
subscribes, prints ``subscribed`` and then stalls for ``SLEEP_S`` seconds on every sample it
is given (Zenoh's receive thread for this session stalls with it), until it is killed.
"""

from __future__ import annotations

import sys
import threading
import time

import zenoh

from fleet.runtime.transport import ZenohEndpoints, make_zenoh_config, open_session


def main(endpoint: str, namespace: str, sleep_s: float) -> None:
    stalls = [0]

    def on_sample(_sample: zenoh.Sample) -> None:
        stalls[0] += 1
        time.sleep(sleep_s)

    conf = make_zenoh_config(ZenohEndpoints(connect=(endpoint,), mode="client"), 1000, 4)
    with open_session(conf) as session:
        session.declare_subscriber(f"{namespace}/**", on_sample)
        print("subscribed", flush=True)
        threading.Event().wait()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], float(sys.argv[3]))
