"""An OpenAI-compatible chat-completions endpoint on 127.0.0.1 that answers the VLM planner's three prompts with
the offline planner's answers (a stand-in for a VLM, and its replies say so), and fails on a schedule.

It lets the HTTP planner path (`planner.kind: openai`: the client, retries, repair, plan errors) run end to end
with no model and no network: the outage cases of `veritas reliability outages` point a flywheel at it and
take it down mid-run. The frame arrives as the PNG the client sends; the instruction is read back from the
prompt; the trace is drawn with the camera calibration of the suite (fixed per image size) from the robot's home
pose, which is where every episode starts.
"""

from __future__ import annotations

import base64
import json
import re
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np

from veritas_core.envs.tabletop.env import HOME_TCP, TabletopEnv
from veritas_core.planning import prompts
from veritas_core.planning.planners import OfflinePlanner, PlanningFrame

INSTRUCTION = re.compile(r"Instruction: (.+?)\.\n")


def completion(text: str) -> dict:
    return {"id": "stand-in", "object": "chat.completion", "model": "offline-stand-in",
            "choices": [{"index": 0, "message": {"role": "assistant", "content": text},
                         "finish_reason": "stop"}]}  # fmt: skip


class StandInAnswers:
    """The offline planner's answer to each prompt, from the frame and instruction alone."""

    def __init__(self, task: str = "stack_cube") -> None:
        self.task = task  # any task of the suite: they share the camera
        self.planner = OfflinePlanner()
        self._cameras: dict[int, object] = {}
        self._lock = threading.Lock()

    def camera(self, size: int):
        with self._lock:
            if size not in self._cameras:
                env = TabletopEnv(self.task, image_size=size)
                self._cameras[size] = env.camera
                env.close()
            return self._cameras[size]

    def answer(self, prompt: str, rgb: np.ndarray) -> str:
        found = INSTRUCTION.search(prompt)
        if found is None:
            raise ValueError("no 'Instruction: ...' line in the prompt")
        frame = PlanningFrame(rgb, found.group(1), self.camera(int(rgb.shape[1])), HOME_TCP)
        source, target, detection = self.planner._objects(frame)
        if prompt.startswith(prompts.CONSTRAINTS_PROMPT[:40]):
            return self.planner.reference_reply()
        if "List the objects" in prompt:
            objects = [{"name": o.name, "role": o.role, "box": [round(float(b), 1) for b in o.box]}
                       for o in (source, target)]  # fmt: skip
            return json.dumps({"objects": objects})
        return self.planner.trace_reply(frame, source, target, detection)


class StandInEndpoint:
    """`with StandInEndpoint() as vlm:` serves on `vlm.base_url`. `fail_for(seconds, status)` answers every
    request with `status` for that long; `die_for(seconds)` closes the listener (connections are refused) and
    opens it again on the same port. `after_calls` delays either until that many more requests were answered."""

    def __init__(self, answers: StandInAnswers | None = None) -> None:
        self.answers = answers or StandInAnswers()
        self.answered = 0
        self.failed = 0
        self.refused_from: list[float] = []  # when the listener went down (monotonic), for the harness's log
        self._failing_until = 0.0
        self._failing_status = 500
        self._pending: tuple[str, int, float, int] | None = None  # (fault, after_calls, seconds, status)
        self._lock = threading.Lock()
        self._port = 0
        self._server: ThreadingHTTPServer | None = None
        self._closed = False

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self._port}/v1"

    def _handler(self):
        endpoint = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:  # requests are counted, not printed
                pass

            def do_POST(self) -> None:
                status, text = endpoint._respond(self.rfile.read(int(self.headers.get("Content-Length", 0))))
                data = json.dumps(completion(text) if status == 200 else {"error": {"message": text}}).encode()
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):
                    pass

        return Handler

    def _respond(self, raw: bytes) -> tuple[int, str]:
        import cv2

        with self._lock:
            if time.monotonic() < self._failing_until:
                self.failed += 1
                return self._failing_status, "stand-in endpoint: failing on purpose"
        try:
            content = json.loads(raw)["messages"][0]["content"]
            prompt = next(part["text"] for part in content if part.get("type") == "text")
            url = next(part["image_url"]["url"] for part in content if part.get("type") == "image_url")
            png = np.frombuffer(base64.b64decode(url.split(",", 1)[1]), dtype=np.uint8)
            rgb = cv2.cvtColor(cv2.imdecode(png, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            text = self.answers.answer(prompt, rgb)
        except Exception as exc:  # a request it cannot answer is the client's 400, as a real server's would be
            return 400, f"stand-in endpoint cannot answer: {type(exc).__name__}: {exc}"
        with self._lock:
            self.answered += 1
            pending = self._pending
            if pending and self.answered >= pending[1]:
                self._pending = None
                fault, _, seconds, status = pending
                if fault == "fail":
                    self._failing_until, self._failing_status = time.monotonic() + seconds, status
                else:  # shut down from another thread: a request thread must not wait on serve_forever
                    threading.Thread(target=self._die, args=(seconds,), daemon=True).start()
        return 200, text

    def fail_for(self, seconds: float, status: int = 500, *, after_calls: int = 0) -> None:
        with self._lock:
            if after_calls:
                self._pending = ("fail", self.answered + after_calls, seconds, status)
            else:
                self._failing_until, self._failing_status = time.monotonic() + seconds, status

    def die_for(self, seconds: float, *, after_calls: int = 0) -> None:
        with self._lock:
            self._pending = ("die", self.answered + after_calls, seconds, 0) if after_calls else None
        if not after_calls:
            self._die(seconds)

    def _die(self, seconds: float) -> None:
        """Down now; up again `seconds` later (from a thread: the caller may be one of the server's own)."""
        self.refused_from.append(time.monotonic())
        self._stop()
        timer = threading.Timer(seconds, lambda: None if self._closed else self._start())
        timer.daemon = True
        timer.start()

    def _start(self) -> None:
        self._server = ThreadingHTTPServer(("127.0.0.1", self._port), self._handler())
        self._server.daemon_threads = True
        self._port = self._server.server_address[1]
        threading.Thread(target=self._server.serve_forever, daemon=True).start()

    def _stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None

    def __enter__(self) -> StandInEndpoint:
        self._start()
        return self

    def __exit__(self, *exc) -> None:
        self._closed = True
        self._stop()
