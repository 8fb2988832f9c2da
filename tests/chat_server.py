"""A local OpenAI-compatible chat-completions server on 127.0.0.1 for the VLM client tests.

It answers from a script: each request pops the next (status, body, delay_s, headers) step; the last step repeats.
It records the requests (headers and JSON bodies) so tests can check what the client sent.
"""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from veritas_core.planning.stand_in_endpoint import completion  # noqa: F401  the tests' replies, as the stand-in's


class ChatServer:
    def __init__(self) -> None:
        self.script: list[tuple[int, object, float, dict]] = []
        self.requests: list[dict] = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:  # keep test output clean
                pass

            def do_POST(self) -> None:
                length = int(self.headers.get("Content-Length", 0))
                body = json.loads(self.rfile.read(length) or b"{}")
                server.requests.append({"path": self.path, "headers": dict(self.headers), "body": body})
                status, payload, delay, headers = server.script.pop(0) if len(server.script) > 1 else server.script[0]
                if callable(payload):
                    payload = payload(body)
                if delay:
                    time.sleep(delay)
                data = (payload if isinstance(payload, str) else json.dumps(payload)).encode()
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    for k, v in headers.items():
                        self.send_header(k, v)
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):
                    pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def reply(self, status: int = 200, payload: object = None, delay: float = 0.0, headers: dict | None = None):
        self.script.append((status, payload, delay, headers or {}))
        return self

    def __enter__(self) -> ChatServer:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
