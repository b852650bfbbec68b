"""A moto S3 server on loopback whose HTTP side can be stopped and started again, its objects kept.

    python tests/cloud/s3_server.py PORT

moto's own application (the one `python -m moto.server` serves) in werkzeug's threaded server.
Signals: SIGUSR1 stops it: the listening socket is closed and every open connection is cut, so a
client sees refused and reset connections, as from a server that went down; SIGUSR2 listens
again on the same port; SIGTERM ends the process. The objects live in this process's memory (as
on a real server's disks), so they are there again after a restart. One line on stdout after
each change: "serving PORT" or "stopped".
"""

from __future__ import annotations

import logging
import signal
import socket
import sys
import threading

from moto.moto_server.werkzeug_app import DomainDispatcherApplication, create_backend_app
from werkzeug.serving import ThreadedWSGIServer


class _TrackingServer(ThreadedWSGIServer):
    """Keeps its open connections, so that stopping can cut them (keep-alive ones included)."""

    def __init__(self, *args, **kwargs):
        self.connections: set[socket.socket] = set()
        self._lock = threading.Lock()
        super().__init__(*args, **kwargs)

    def process_request(self, request, client_address):
        with self._lock:
            self.connections.add(request)
        super().process_request(request, client_address)

    def shutdown_request(self, request):
        with self._lock:
            self.connections.discard(request)
        super().shutdown_request(request)

    def cut(self) -> None:
        with self._lock:
            open_now = list(self.connections)
        for conn in open_now:
            try:
                conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass


def main(argv: list[str]) -> None:
    port = int(argv[0])
    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    app = DomainDispatcherApplication(create_backend_app)
    signals = {signal.SIGUSR1, signal.SIGUSR2, signal.SIGTERM, signal.SIGINT}
    signal.pthread_sigmask(signal.SIG_BLOCK, signals)  # delivered to sigwait below, threads included

    server = None
    thread = None

    def start():
        nonlocal server, thread
        server = _TrackingServer("127.0.0.1", port, app)
        thread = threading.Thread(target=server.serve_forever, daemon=True)
        thread.start()
        print(f"serving {port}", flush=True)

    def stop():
        nonlocal server
        server.shutdown()
        server.server_close()
        server.cut()
        server = None
        print("stopped", flush=True)

    start()
    while True:
        received = signal.sigwait(signals)
        if received == signal.SIGUSR1 and server is not None:
            stop()
        elif received == signal.SIGUSR2 and server is None:
            start()
        elif received in (signal.SIGTERM, signal.SIGINT):
            if server is not None:
                stop()
            return


if __name__ == "__main__":
    main(sys.argv[1:])
