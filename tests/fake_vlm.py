"""A local stand-in for an OpenAI-compatible chat-completions endpoint (a VLM behind vLLM).

    with FakeVlm() as vlm:            # http.server on 127.0.0.1, an ephemeral port, in a thread
        vlm.plan.extend(["malformed", "good"])   # what the next requests get, then ``vlm.default``
        ... VlmSettings(url=vlm.url, ...)

Good replies follow the prompts of ``urbannav_jax/curate/prompts``: the landmark question (its
text holds ``"landmarks"``) gets three proposals: a kiosk right of centre (kept), a faint sign
(confidence 0.2, dropped) and a parked car (dropped: a vehicle); the instruction question names
the landmark from its prompt. Behaviours: ``good``, ``fenced`` (good, inside a ```json fence),
``malformed`` (prose, not JSON), ``bad_box`` (a box outside the image), ``not_chat`` (HTTP 200
without ``choices``), ``slow:S`` (good after S seconds), ``429`` (with ``Retry-After: 0``),
``500``, ``404``.

``GET /v1/models`` lists ``vlm.models`` (the config's default model unless a test changes it;
``None`` answers 404, as a server without that route does); it is not counted in ``requests``.
"""

from __future__ import annotations

import collections
import json
import re
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from urbannav_jax.config import CurateConfig

KIOSK = "blue newspaper kiosk"
# The kiosk's box: centre at 60% of the width, height 1/4 of the image (see landmark_reply).


def landmark_reply(width: int, height: int) -> dict:
    kx, kh = 0.6 * width, 0.25 * height
    return {"landmarks": [
        {"name": KIOSK, "bbox": [kx - 0.05 * width, 0.4 * height, kx + 0.05 * width, 0.4 * height + kh],
         "confidence": 0.9},
        {"name": "faint sign", "bbox": [2, 2, 20, 12], "confidence": 0.2},
        {"name": "parked car", "bbox": [0.1 * width, 0.5 * height, 0.3 * width, 0.8 * height], "confidence": 0.95},
    ]}


def _question(body: dict) -> str:
    parts = body["messages"][0]["content"]
    return next(p["text"] for p in parts if p.get("type") == "text")


def good_reply(body: dict) -> str:
    text = _question(body)
    size = re.search(r"(\d+) x (\d+) pixels", text)
    width, height = (int(size.group(1)), int(size.group(2))) if size else (640, 360)
    if '"landmarks"' in text:
        return json.dumps(landmark_reply(width, height))
    name = re.search(r'landmark "(.+?)"', text)
    return json.dumps({"instruction": f"Walk straight ahead along the pavement and stop at the "
                                      f"{name.group(1) if name else 'landmark'} on your right."})


class FakeVlm:
    def __init__(self, default: str = "good"):
        self.default = default
        self.plan: collections.deque[str] = collections.deque()
        self.requests = 0
        self.behaviours: list[str] = []
        self.in_flight = 0
        self.max_in_flight = 0
        self.delay_s = 0.0  # added to every request (to see concurrency)
        self.models: list[str] | None = [CurateConfig().vlm_model]
        self._lock = threading.Lock()
        self._server: ThreadingHTTPServer | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self._server.server_address[1]}"

    def _next(self) -> str:
        with self._lock:
            self.requests += 1
            self.in_flight += 1
            self.max_in_flight = max(self.max_in_flight, self.in_flight)
            behaviour = self.plan.popleft() if self.plan else self.default
            self.behaviours.append(behaviour)
            return behaviour

    def _done(self) -> None:
        with self._lock:
            self.in_flight -= 1

    def __enter__(self) -> FakeVlm:
        fake = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):  # quiet
                pass

            def _send(self, code: int, payload: bytes, headers: dict | None = None) -> None:
                self.send_response(code)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(payload)))
                for k, v in (headers or {}).items():
                    self.send_header(k, v)
                self.end_headers()
                # Out of flight before the client can read the answer: counted after the write, a
                # descheduled server thread overlapped the client's next request (max_in_flight 3 of 2).
                self._finish_request()
                try:
                    self.wfile.write(payload)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (a timeout test)

            def do_GET(self):
                if self.path != "/v1/models" or fake.models is None:
                    return self._send(404, b'{"error": "not found"}')
                listing = {"object": "list", "data": [{"id": m, "object": "model"} for m in fake.models]}
                self._send(200, json.dumps(listing).encode())

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                if self.path != "/v1/chat/completions":
                    return self._send(404, b'{"error": "not found"}')
                behaviour = fake._next()
                self._counted = True
                try:
                    time.sleep(fake.delay_s)
                    self._answer(behaviour, body)
                finally:
                    self._finish_request()

            def _finish_request(self) -> None:
                if getattr(self, "_counted", False):
                    self._counted = False
                    fake._done()

            def _answer(self, behaviour: str, body: dict) -> None:
                if behaviour.startswith("slow:"):
                    time.sleep(float(behaviour.split(":")[1]))
                    behaviour = "good"
                if behaviour in ("429", "500", "404"):
                    return self._send(int(behaviour), b'{"error": "busy"}', {"Retry-After": "0"})
                if behaviour == "not_chat":
                    return self._send(200, b'{"object": "error"}')
                content = {"good": lambda: good_reply(body),
                           "fenced": lambda: "Here you are:\n```json\n" + good_reply(body) + "\n```",
                           "malformed": lambda: "I see a street with some shops and a kiosk.",
                           "bad_box": lambda: json.dumps({"landmarks": [
                               {"name": "sign", "bbox": [10, 10, 5000, 20], "confidence": 0.9}]})}[behaviour]()
                reply = {"id": "x", "object": "chat.completion", "model": body.get("model"),
                         "choices": [{"index": 0, "message": {"role": "assistant", "content": content},
                                      "finish_reason": "stop"}]}
                self._send(200, json.dumps(reply).encode())

        self._server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._server.daemon_threads = True
        threading.Thread(target=self._server.serve_forever, daemon=True).start()
        return self

    def __exit__(self, *exc) -> None:
        self._server.shutdown()
        self._server.server_close()
