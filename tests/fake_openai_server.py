"""A scriptable fake OpenAI chat-completions server on 127.0.0.1 for tests (no network needed).

Two ways to script it:

* a list of behaviours consumed one per request, in arrival order, falling back to ``default`` when
  the list runs out::

      with FakeOpenAIServer([status(500), reply('{"x": 1}')]) as srv:
          cfg = LLMEndpointConfig(base_url=srv.base_url, ...)

* a handler ``(request_json) -> (status, body, delay)`` (or ``-> Behaviour``), for replies that depend
  on the prompt::

      def handler(req):
          return 200, chat_completion(content_for(req["messages"])), 0.0

``body`` may be a dict (sent as JSON), a str or bytes (sent verbatim). The server records every
request body (``requests``), headers (``headers``), and the peak number of requests it was handling
at once (``max_in_flight``).
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

Body = dict | str | bytes


def chat_completion(content: str | None, model: str = "fake-model", refusal: str | None = None) -> dict:
    """An OpenAI-shaped chat.completion body whose first choice says ``content``."""
    message: dict[str, Any] = {"role": "assistant", "content": content}
    if refusal is not None:
        message["refusal"] = refusal
    return {
        "id": "chatcmpl-fake",
        "object": "chat.completion",
        "created": int(time.time()),
        "model": model,
        "choices": [{"index": 0, "message": message, "finish_reason": "stop"}],
        "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2},
    }


@dataclass
class Behaviour:
    """What the server does for one request: wait ``delay`` s, then answer ``status`` / ``body``."""

    status: int = 200
    body: Body = field(default_factory=lambda: chat_completion("{}"))
    delay: float = 0.0
    headers: dict[str, str] = field(default_factory=dict)


def reply(content: str, delay: float = 0.0) -> Behaviour:
    """A good completion whose message content is ``content`` (pass a JSON string for schemas)."""
    return Behaviour(200, chat_completion(content), delay)


def reply_json(obj: Any, delay: float = 0.0) -> Behaviour:
    """A good completion whose content is ``obj`` serialised as JSON."""
    return reply(json.dumps(obj), delay)


def malformed(text: str = '{"width": 1.0, "height": ') -> Behaviour:
    """A completion whose content is not valid JSON."""
    return reply(text)


def status(code: int, message: str = "fake error", headers: dict[str, str] | None = None) -> Behaviour:
    """An HTTP error with an OpenAI-style error body."""
    return Behaviour(code, {"error": {"message": message, "type": "fake", "code": code}}, 0.0, headers or {})


def rate_limited(retry_after: float | str = 1) -> Behaviour:
    """HTTP 429 with a ``Retry-After`` header (seconds)."""
    return status(429, "rate limited", {"Retry-After": str(retry_after)})


def slow(delay: float, content: str = "{}") -> Behaviour:
    """A good completion sent only after ``delay`` seconds (use a delay above the client timeout)."""
    return reply(content, delay)


Handler = Callable[[dict], "Behaviour | tuple[int, Body, float]"]


class FakeOpenAIServer:
    """Threaded HTTP server implementing ``POST /v1/chat/completions``; a context manager.

    ``script`` is a handler function or an iterable of behaviours; ``default`` answers once a list
    is exhausted (by default an empty JSON object ``{}`` as content).
    """

    def __init__(
        self,
        script: Handler | Iterable[Behaviour] | None = None,
        default: Behaviour | Handler | None = None,
    ) -> None:
        """Prepare the server; it starts listening on ``__enter__`` / ``start()``."""
        self._handler: Handler | None = script if callable(script) else None
        self._queue: deque[Behaviour] = deque([] if script is None or callable(script) else script)
        self._default = default if default is not None else Behaviour()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.requests: list[dict] = []
        self.headers: list[dict[str, str]] = []
        self.paths: list[str] = []
        self.in_flight = 0
        self.max_in_flight = 0
        self._httpd: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None

    # -- scripting ---------------------------------------------------------------------------------

    def push(self, *behaviours: Behaviour) -> None:
        """Append behaviours to the script (e.g. between two phases of a test)."""
        with self._lock:
            self._queue.extend(behaviours)

    @property
    def request_count(self) -> int:
        """Number of requests received so far (any path)."""
        with self._lock:
            return len(self.requests)

    @property
    def base_url(self) -> str:
        """``http://127.0.0.1:<port>/v1`` — pass as ``LLMEndpointConfig.base_url``."""
        if self._httpd is None:
            raise RuntimeError("server not started")
        return f"http://127.0.0.1:{self._httpd.server_address[1]}/v1"

    def _next_behaviour(self, request_json: dict) -> Behaviour:
        with self._lock:
            queued = self._queue.popleft() if self._queue else None
        if queued is not None:
            return queued
        source = self._handler if self._handler is not None else self._default
        if isinstance(source, Behaviour):
            return source
        out = source(request_json)
        if isinstance(out, Behaviour):
            return out
        code, body, delay = out
        return Behaviour(code, body, delay)

    # -- lifecycle ---------------------------------------------------------------------------------

    def start(self) -> FakeOpenAIServer:
        """Bind an OS-assigned port on 127.0.0.1 and serve in a daemon thread."""
        server = self

        class _RequestHandler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"  # keep-alive, like a real server

            def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - stdlib signature
                pass  # keep pytest output clean

            def do_POST(self) -> None:  # noqa: N802 - stdlib naming
                length = int(self.headers.get("Content-Length", "0"))
                raw = self.rfile.read(length)
                try:
                    request_json = json.loads(raw or b"{}")
                except json.JSONDecodeError:
                    request_json = {"_unparseable": raw.decode("utf-8", "replace")}
                with server._lock:
                    server.requests.append(request_json)
                    server.headers.append({k.lower(): v for k, v in self.headers.items()})
                    server.paths.append(self.path)
                    server.in_flight += 1
                    server.max_in_flight = max(server.max_in_flight, server.in_flight)
                try:
                    if self.path.rstrip("/") != "/v1/chat/completions":
                        behaviour = status(404, f"no route {self.path}")
                    else:
                        behaviour = server._next_behaviour(request_json)
                    if behaviour.delay > 0 and server._stop.wait(behaviour.delay):
                        return  # shutting down: drop the connection
                    self._send(behaviour)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client timed out and hung up; that is the point of a slow reply
                finally:
                    with server._lock:
                        server.in_flight -= 1

            def _send(self, behaviour: Behaviour) -> None:
                body = behaviour.body
                if isinstance(body, dict):
                    data, ctype = json.dumps(body).encode(), "application/json"
                elif isinstance(body, str):
                    data, ctype = body.encode(), "text/plain; charset=utf-8"
                else:
                    data, ctype = bytes(body), "application/octet-stream"
                self.send_response(behaviour.status)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(data)))
                for name, value in behaviour.headers.items():
                    self.send_header(name, value)
                self.end_headers()
                self.wfile.write(data)
                self.wfile.flush()

        class _Server(ThreadingHTTPServer):
            daemon_threads = True

            def handle_error(self, request: Any, client_address: Any) -> None:
                pass  # client disconnects after timeouts are expected noise

        self._httpd = _Server(("127.0.0.1", 0), _RequestHandler)
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.05})
        self._thread.daemon = True
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving and release the port; sleeping slow replies are abandoned."""
        self._stop.set()
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def __enter__(self) -> FakeOpenAIServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
