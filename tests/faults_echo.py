"""Echo round trips over TCP on loopback, run inside a test's own network namespace.

``python faults_echo.py PORT COUNT SIZE TIMEOUT_S``: serves an echo on 127.0.0.1:PORT,
sends COUNT messages of SIZE bytes through it and checks every byte comes back in order.
Prints one JSON line: ``{"ok", "bytes", "error"}``. Every socket call is bounded by
TIMEOUT_S, and the whole run by COUNT round trips.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import threading


def serve(listener: socket.socket) -> None:
    conn, _ = listener.accept()
    with conn:
        while data := conn.recv(65536):
            conn.sendall(data)


def recv_exact(sock: socket.socket, size: int) -> bytes:
    chunks, got = [], 0
    while got < size:
        chunk = sock.recv(size - got)
        if not chunk:
            raise ConnectionError("closed early")
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def main(port: int, count: int, size: int, timeout_s: float) -> dict:
    listener = socket.create_server(("127.0.0.1", port))
    threading.Thread(target=serve, args=(listener,), daemon=True).start()
    moved = 0
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as sock:
            for _ in range(count):
                payload = os.urandom(size)
                sock.sendall(payload)
                if recv_exact(sock, size) != payload:
                    return {"ok": False, "bytes": moved, "error": "corrupted"}
                moved += size
    except (OSError, ConnectionError) as exc:
        return {"ok": False, "bytes": moved, "error": type(exc).__name__}
    finally:
        listener.close()
    return {"ok": True, "bytes": moved, "error": None}


if __name__ == "__main__":
    port, count, size, timeout_s = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
    print(json.dumps(main(port, count, size, timeout_s)), flush=True)
