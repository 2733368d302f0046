"""A small HTTP server of the tests' own on 127.0.0.1, for the hostile-server cases of ``--backend openai``.

Each route (``"GET /v1/models"``, ``"POST /v1/chat/completions"``) is a function of the request
(:class:`Request`) that writes its answer itself, byte by byte if it likes: an answer that drips its
headers or body, a body that never ends, an error that echoes the ``Authorization`` header, a
content of any JSON type, a model list of any shape. Everything is stdlib and in-process; the
server listens on a free port and :meth:`HostileServer.stop` (or leaving the ``with`` block) stops
it and every answer still being written.
"""
from __future__ import annotations

import json
import threading
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import schemas

STRATEGY = ("When driving in the current scenario, the driving decision-making thinking process is: the road ahead "
            "is clear, so keep the lane and hold a steady speed while watching the vehicles around.")
COMMAND = schemas.format_command(schemas.ALL_COMBINATIONS[0])
MODEL = "hostile/model"


class Stopped(Exception):
    """The server is stopping: an answer still being written ends here."""


class Request:
    """One request as a route sees it, and the means to answer it."""

    def __init__(self, handler: BaseHTTPRequestHandler, server: HostileServer, body: bytes) -> None:
        self.handler, self.server, self.body = handler, server, body
        self.headers = handler.headers

    def json(self):
        return json.loads(self.body or b"null")

    def prompt(self) -> str:
        """The text part of a chat request's user turn."""
        parts = self.json()["messages"][0]["content"]
        return next(p["text"] for p in parts if p.get("type") == "text")

    def write(self, data: bytes) -> None:
        if self.server.stopping.is_set():
            raise Stopped
        self.handler.wfile.write(data)
        self.handler.wfile.flush()

    def drip(self, data: bytes, every_s: float) -> None:
        """Write ``data`` one byte every ``every_s`` seconds."""
        for i in range(len(data)):
            self.write(data[i:i + 1])
            if self.server.stopping.wait(every_s):
                raise Stopped

    def head(self, status: int, headers: dict[str, str]) -> bytes:
        lines = [f"HTTP/1.1 {status} X"] + [f"{k}: {v}" for k, v in headers.items()]
        return ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1")

    def send(self, status: int, body: bytes, ctype: str = "application/json", extra: dict | None = None) -> None:
        self.write(self.head(status, {"Content-Type": ctype, "Content-Length": str(len(body)), **(extra or {})}) + body)

    def send_json(self, status: int, obj) -> None:
        self.send(status, json.dumps(obj).encode())


def completion(content) -> dict:
    """A chat completion whose message ``content`` is ``content`` (any JSON value)."""
    return {"id": "c1", "object": "chat.completion", "created": 0, "model": MODEL,
            "choices": [{"index": 0, "finish_reason": "stop", "message": {"role": "assistant", "content": content}}]}


def models(*ids, owned_by: str = "someone") -> dict:
    return {"object": "list", "data": [{"id": i, "object": "model", "owned_by": owned_by} for i in ids]}


def answer_prompts(req: Request) -> None:
    """A well-behaved chat route: a valid command to the command prompt, a valid strategy to any other."""
    req.send_json(200, completion(COMMAND if "Command Types" in req.prompt() else STRATEGY))


Route = Callable[[Request], None]


class HostileServer:
    """Routes -> answers on 127.0.0.1:``port``; ``url`` is the ``/v1`` base ``--server`` takes.
    ``received`` counts requests by route; ``seen`` keeps each request's headers (names in lower case)."""

    def __init__(self, routes: dict[str, Route] | None = None) -> None:
        self.routes: dict[str, Route] = {"GET /v1/models": lambda r: r.send_json(200, models(MODEL)),
                                         "POST /v1/chat/completions": answer_prompts, **(routes or {})}
        self.received: dict[str, int] = {}
        self.seen: list[dict[str, str]] = []
        self.stopping = threading.Event()
        self._lock = threading.Lock()
        owner = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args) -> None:
                pass

            def _any(self) -> None:
                n = int(self.headers.get("Content-Length") or 0)
                body = self.rfile.read(n) if n else b""
                route = f"{self.command} {self.path}"
                with owner._lock:
                    owner.received[route] = owner.received.get(route, 0) + 1
                    owner.seen.append({k.lower(): v for k, v in self.headers.items()})
                fn = owner.routes.get(route)
                try:
                    if fn is None:
                        Request(self, owner, body).send_json(404, {"detail": "Not Found"})
                    else:
                        fn(Request(self, owner, body))
                except (Stopped, BrokenPipeError, ConnectionResetError):
                    self.close_connection = True

            do_GET = do_POST = _any

        class Server(ThreadingHTTPServer):
            daemon_threads = True

            def handle_error(self, request, client_address) -> None:
                pass

        self._srv = Server(("127.0.0.1", 0), Handler)
        self.port = self._srv.server_address[1]
        self._thread = threading.Thread(target=self._srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    def start(self) -> HostileServer:
        self._thread.start()
        return self

    def stop(self) -> None:
        self.stopping.set()
        self._srv.shutdown()
        self._srv.server_close()

    def __enter__(self) -> HostileServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
