"""A TCP proxy that holds every byte a fixed delay before passing it on, each direction.

``python -m tests.faults.delay_proxy UPSTREAM_UNIX_SOCKET DELAY_S PORT_FILE`` listens on
127.0.0.1 (a free port, written to PORT_FILE) of the network namespace it runs in, and
forwards each connection to the Unix socket UPSTREAM (the hub router listens there too; a
Unix socket is reached by path from any network namespace). Started with ``ip netns exec``
inside a namespace whose loopback drops packets, it gives the robots behind it a link with
loss (the kernel's) and delay (ours). Once a second it prints a JSON line of counters.
"""

from __future__ import annotations

import json
import queue
import signal
import socket
import sys
import threading
import time
from pathlib import Path


class DelayProxy:
    def __init__(self, upstream: str, delay_s: float) -> None:
        self.upstream = upstream
        self.delay_s = delay_s
        self.lock = threading.Lock()
        self.stats = {"connections": 0, "bytes_up": 0, "bytes_down": 0, "late_s": 0.0}
        self.srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(64)
        self.port = int(self.srv.getsockname()[1])

    def serve(self) -> None:
        while True:
            down, _ = self.srv.accept()
            try:
                up = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                up.connect(self.upstream)
            except OSError:
                down.close()
                continue
            down.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self.lock:
                self.stats["connections"] += 1
            self._pipe(down, up, "bytes_up")
            self._pipe(up, down, "bytes_down")

    def _pipe(self, src: socket.socket, dst: socket.socket, counter: str) -> None:
        q: queue.Queue[tuple[float, bytes] | None] = queue.Queue()

        def reader() -> None:
            while True:
                try:
                    data = src.recv(65536)
                except OSError:
                    data = b""
                if not data:
                    q.put(None)
                    return
                q.put((time.monotonic() + self.delay_s, data))

        def writer() -> None:
            while True:
                item = q.get()
                if item is None:
                    break
                due, data = item
                wait = due - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                try:
                    dst.sendall(data)
                except OSError:
                    break
                with self.lock:
                    self.stats[counter] += len(data)
                    self.stats["late_s"] = max(self.stats["late_s"], -wait)
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

        for fn in (reader, writer):
            threading.Thread(target=fn, daemon=True).start()


def main(upstream: str, delay_s: float, port_file: str) -> None:
    proxy = DelayProxy(upstream, delay_s)
    threading.Thread(target=proxy.serve, daemon=True).start()
    tmp = Path(port_file + ".tmp")
    tmp.write_text(str(proxy.port))
    tmp.replace(port_file)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    while not stop.wait(1.0):
        with proxy.lock:
            print(json.dumps(proxy.stats), flush=True)
    with proxy.lock:
        print(json.dumps(proxy.stats), flush=True)


if __name__ == "__main__":
    main(sys.argv[1], float(sys.argv[2]), sys.argv[3])
