"""``gmflow loadtest``: a ghz-style load tester for ``gmflow.v1.PoseRefiner``.

    gmflow loadtest --target localhost:50051 --concurrency 4 --total 200
    gmflow loadtest --target localhost:50051 --rps 20 --duration 30 --concurrency 16 --json out.json

Two modes:

* **closed loop** (``--rps 0``, the default): ``--concurrency`` callers each send the next
  request as soon as their previous one answered.  Latency is measured from the actual send.
* **open loop** (``--rps R``): request ``i`` is *due* at ``t0 + i / R`` whatever the server
  does.  At most ``--concurrency`` calls are in flight; a request that finds the cap full is
  sent late, and its latency is measured from the time it was due, not from when it was
  finally sent, so a slow server cannot hide its queueing behind a slowed-down client
  (no *coordinated omission*).  The report says how far the achieved send rate fell short.

Requests come from scenes of the demo objects generated up front (``--scenes`` distinct
ones, reused round-robin), or from a recorded file (``--requests-file``) written by
``--record``: protobuf's length-delimited format, a varint byte length before each message,
the messages being the ``--rpc``'s request type (``TrackPoseRequest`` for TrackPose, where
each ``start`` message opens a new stream).  Requests are spread round-robin over
``--connections`` channels, each its own TCP connection.

One TrackPose "request" is one whole stream (a start and ``--track-frames`` frames); its
latency is the stream's, and the server refines every frame of it.
"""

from __future__ import annotations

import argparse
import bisect
import itertools
import json
import math
import re
import sys
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Callable, Iterator, Sequence, TextIO

import grpc
import numpy as np

from gmflow.v1 import refiner_pb2 as pb
from gmflow.v1 import refiner_pb2_grpc as pb_grpc

RPCS = ("RefinePose", "RefinePoses", "TrackPose")
REQUEST_TYPES = {"RefinePose": pb.RefinePoseRequest, "RefinePoses": pb.RefinePosesRequest,
                 "TrackPose": pb.TrackPoseRequest}
PERCENTILES = (50.0, 90.0, 95.0, 99.0, 99.9)
DEFAULT_TOTAL = 200  # ghz's default when neither --total nor --duration is given


# ----------------------------------------------------------------------------- histogram


class LatencyHistogram:
    """Latencies in logarithmic buckets (HdrHistogram-style): constant memory, O(1) record,
    and every quantile within ``precision`` (relative) of the true sample quantile.

    Bucket ``i`` holds ``[lowest * g**i, lowest * g**(i+1))`` with ``g = (1 + precision)**2``;
    a quantile is read as the geometric centre of its bucket, at most ``sqrt(g) - 1 =
    precision`` away from any value in it.  Count, sum, min and max are exact.  Units are
    whatever the caller records (seconds here).  Not thread-safe: :class:`Report` locks.
    """

    def __init__(self, precision: float = 0.005, lowest: float = 1e-6, highest: float = 1e4) -> None:
        self.precision = precision
        self.lowest = lowest
        self._log_growth = 2.0 * math.log1p(precision)
        self._counts = [0] * (int(math.ceil(math.log(highest / lowest) / self._log_growth)) + 1)
        self.count = 0
        self.total = 0.0
        self.min = math.inf
        self.max = -math.inf

    def _index(self, value: float) -> int:
        if value <= self.lowest:
            return 0
        return min(int(math.log(value / self.lowest) / self._log_growth), len(self._counts) - 1)

    def _centre(self, index: int) -> float:
        return self.lowest * math.exp((index + 0.5) * self._log_growth)

    def _upper_edge(self, index: int) -> float:
        return self.lowest * math.exp((index + 1) * self._log_growth)

    def record(self, value: float) -> None:
        self._counts[self._index(value)] += 1
        self.count += 1
        self.total += value
        self.min = min(self.min, value)
        self.max = max(self.max, value)

    @property
    def mean(self) -> float:
        return self.total / self.count if self.count else math.nan

    def percentiles(self, qs: Sequence[float]) -> list[float]:
        """``numpy.percentile(samples, qs)`` (linear interpolation between order statistics),
        each order statistic read from its bucket; NaN when empty."""
        if not self.count:
            return [math.nan] * len(qs)
        cumulative = list(itertools.accumulate(self._counts))

        def order_statistic(k: int) -> float:  # k-th smallest, 0-based
            if k == 0:
                return self.min
            if k == self.count - 1:
                return self.max
            centre = self._centre(bisect.bisect_right(cumulative, k))
            return min(max(centre, self.min), self.max)

        out = []
        for q in qs:
            rank = q / 100.0 * (self.count - 1)
            lo = int(math.floor(rank))
            v_lo, v_hi = order_statistic(lo), order_statistic(min(lo + 1, self.count - 1))
            out.append(v_lo + (rank - lo) * (v_hi - v_lo))
        return out

    def percentile(self, q: float) -> float:
        return self.percentiles([q])[0]

    def bins(self, max_bins: int = 12) -> list[tuple[float, int]]:
        """A display histogram: up to ``max_bins`` (upper edge, count) pairs between min and
        max, each a run of whole buckets of equal log-width, so every count is exact."""
        if not self.count:
            return []
        first, last = self._index(self.min), self._index(self.max)
        per_bin = max(1, math.ceil((last - first + 1) / max_bins))
        out = []
        for start in range(first, last + 1, per_bin):
            end = min(start + per_bin, last + 1)
            out.append((min(self._upper_edge(end - 1), self.max), sum(self._counts[start:end])))
        return out


# ----------------------------------------------------------------------------- report


_ID_PATTERN = re.compile(r"\b[0-9a-f]{8,}\b")


def normalise_error(message: str) -> str:
    """Group error messages that differ only by request ids or similar hex tokens."""
    return _ID_PATTERN.sub("<id>", message.strip())[:200]


@dataclass
class Report:
    """Outcome of one load test.  ``record`` is called from worker threads; everything else
    after the run or under ``snapshot``."""

    rpc: str
    concurrency: int
    connections: int
    asked_rps: float = 0.0  # 0 = closed loop
    latencies: LatencyHistogram = field(default_factory=LatencyHistogram)  # every call, seconds
    ok_latencies: LatencyHistogram = field(default_factory=LatencyHistogram)  # calls answered OK
    status_codes: Counter = field(default_factory=Counter)
    errors: Counter = field(default_factory=Counter)  # "CODE: message" -> count
    sent: int = 0
    start: float = 0.0  # perf_counter of the first (intended) send
    last_send: float = 0.0  # perf_counter of the last actual send
    end: float = 0.0  # perf_counter once the last call answered
    max_send_lag_s: float = 0.0  # open loop: the latest a request was sent after its due time
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def open_loop(self) -> bool:
        return self.asked_rps > 0

    def record(self, latency_s: float, code: str, message: str = "") -> None:
        with self._lock:
            self.latencies.record(latency_s)
            self.status_codes[code] += 1
            if code == "OK":
                self.ok_latencies.record(latency_s)
            else:
                self.errors[f"{code}: {normalise_error(message)}"] += 1

    def snapshot(self) -> tuple[int, int, float, float]:
        """(done, errors, p50 s, p99 s) so far, for the progress line."""
        with self._lock:
            p50, p99 = self.latencies.percentiles([50.0, 99.0])
            return self.latencies.count, sum(self.errors.values()), p50, p99

    @property
    def count(self) -> int:
        return self.latencies.count

    @property
    def duration_s(self) -> float:
        return max(self.end - self.start, 1e-9)

    @property
    def send_rate(self) -> float:
        """Sends per second: (sent - 1) over the span from the first due time to the last
        send, which equals the asked rate exactly when every request left on time."""
        span = self.last_send - self.start
        return (self.sent - 1) / span if self.sent > 1 and span > 0 else math.nan

    @property
    def shortfall(self) -> float | None:
        """How far the achieved send rate fell below the asked one (0.1 = 10 % short);
        None in closed loop."""
        if not self.open_loop or not math.isfinite(self.send_rate):
            return None
        return max(0.0, 1.0 - self.send_rate / self.asked_rps)

    @staticmethod
    def _latency_dict(hist: LatencyHistogram) -> dict[str, float]:
        ms = lambda v: round(1e3 * v, 3) if math.isfinite(v) else None
        out = {"mean": ms(hist.mean), "min": ms(hist.min), "max": ms(hist.max)}
        for q, v in zip(PERCENTILES, hist.percentiles(PERCENTILES)):
            out[f"p{q:g}"] = ms(v)
        return out

    def to_dict(self) -> dict:
        shortfall = self.shortfall
        return {
            "rpc": self.rpc,
            "mode": "open" if self.open_loop else "closed",
            "concurrency": self.concurrency,
            "connections": self.connections,
            "asked_rps": self.asked_rps or None,
            "count": self.count,
            "sent": self.sent,
            "ok": self.status_codes.get("OK", 0),
            "duration_s": round(self.duration_s, 4),
            "rps": round(self.count / self.duration_s, 3),
            "send_rate": round(self.send_rate, 3) if math.isfinite(self.send_rate) else None,
            "shortfall_pct": round(100.0 * shortfall, 2) if shortfall is not None else None,
            "max_send_lag_ms": round(1e3 * self.max_send_lag_s, 3) if self.open_loop else None,
            "latency_from": "intended send time" if self.open_loop else "actual send time",
            "latency_ms": self._latency_dict(self.latencies),
            "latency_ok_ms": self._latency_dict(self.ok_latencies),
            "histogram_ms": [{"le": round(1e3 * edge, 3), "count": n} for edge, n in self.latencies.bins()],
            "status_codes": dict(self.status_codes.most_common()),
            "errors": dict(self.errors.most_common()),
        }

    def format_text(self) -> str:
        d = self.to_dict()
        mode = (f"open loop at {self.asked_rps:g}/s, at most {self.concurrency} in flight" if self.open_loop
                else f"closed loop, concurrency {self.concurrency}")
        lines = ["Summary:",
                 f"  RPC:          {self.rpc} ({mode}, {self.connections} connection{'s' * (self.connections > 1)})",
                 f"  Count:        {d['count']} ({d['ok']} OK)",
                 f"  Total:        {d['duration_s']:.2f} s",
                 f"  Requests/sec: {d['rps']:.2f}"]
        lat = d["latency_ms"]
        if self.count:
            lines += [f"  Fastest:      {lat['min']:.2f} ms", f"  Average:      {lat['mean']:.2f} ms",
                      f"  Slowest:      {lat['max']:.2f} ms"]
        if self.open_loop:
            lines += [f"  Asked rate:   {self.asked_rps:.2f}/s; achieved send rate "
                      f"{d['send_rate'] if d['send_rate'] is not None else float('nan'):.2f}/s "
                      f"(short by {d['shortfall_pct'] or 0.0:.1f} %; latest send {d['max_send_lag_ms']:.1f} ms after due)",
                      "  Latency counts from each request's intended send time."]
        if self.count:
            lines += ["", "Latency distribution:"]
            lines += [f"  {name:>6} {lat[name]:10.2f} ms" for name in (f"p{q:g}" for q in PERCENTILES)]
            if self.errors and self.ok_latencies.count:
                ok_ms = d["latency_ok_ms"]
                lines.append(f"  (OK calls only: p50 {ok_ms['p50']:.2f} ms, p99 {ok_ms['p99']:.2f} ms)")
            lines += ["", "Latency histogram (ms, upper edge):"]
            widest = max(n for _, n in self.latencies.bins()) or 1
            for edge, n in self.latencies.bins():
                lines.append(f"  {1e3 * edge:10.2f} [{n:6d}] |{'■' * round(40 * n / widest)}")
        lines += ["", "Status code distribution:"]
        lines += [f"  [{code}] {n} responses" for code, n in self.status_codes.most_common()]
        if self.errors:
            lines += ["", "Error distribution:"]
            lines += [f"  [{n}] {msg}" for msg, n in self.errors.most_common(20)]
        return "\n".join(lines)


# ----------------------------------------------------------------------------- requests


@dataclass
class RequestSet:
    """Requests of one RPC type: messages for the unary RPCs, or for TrackPose one list of
    ``TrackPoseRequest`` (a start, then frames) per stream."""

    rpc: str
    items: list

    def __len__(self) -> int:
        return len(self.items)

    def messages(self) -> Iterator:
        """Flat message sequence (how a request file stores it)."""
        for item in self.items:
            yield from (item if self.rpc == "TrackPose" else [item])

    def with_iterations(self, iterations: int) -> "RequestSet":
        """A copy whose requests ask for ``iterations`` refinement steps (0 = server default)."""
        def fix(msg):
            msg = type(msg).FromString(msg.SerializeToString())
            if isinstance(msg, pb.TrackPoseRequest):
                if msg.HasField("start"):
                    msg.start.iterations = iterations
            else:
                msg.iterations = iterations
            return msg

        items = [[fix(m) for m in item] if self.rpc == "TrackPose" else fix(item) for item in self.items]
        return RequestSet(self.rpc, items)

    def with_passes(self, passes: int | None = None, polish_iterations: int | None = None) -> "RequestSet":
        """A copy whose requests ask for ``passes`` render-and-refine passes (0 = server default)
        and ``polish_iterations`` polish iterations; None leaves a field as it is.  TrackPose
        has no passes (its frames are refined once each); its polish is set in TrackStart."""
        if passes is None and polish_iterations is None:
            return self
        if self.rpc == "TrackPose" and passes is not None:
            raise ValueError("--passes applies to RefinePose and RefinePoses, not TrackPose")

        def fix(msg):
            msg = type(msg).FromString(msg.SerializeToString())
            if isinstance(msg, pb.TrackPoseRequest):
                if msg.HasField("start"):
                    msg.start.polish_iterations = polish_iterations
                return msg
            if passes is not None:
                msg.passes = passes
            if polish_iterations is not None:
                msg.polish_iterations = polish_iterations
            return msg

        items = [[fix(m) for m in item] if self.rpc == "TrackPose" else fix(item) for item in self.items]
        return RequestSet(self.rpc, items)


def _write_varint(out: BinaryIO, value: int) -> None:
    while True:
        byte, value = value & 0x7F, value >> 7
        out.write(bytes([byte | (0x80 if value else 0)]))
        if not value:
            return


def _split_delimited(data: bytes, path: Path) -> Iterator[bytes]:
    pos = 0
    while pos < len(data):
        length, shift = 0, 0
        while True:
            if pos >= len(data) or shift > 63:
                raise ValueError(f"{path}: truncated or corrupt length prefix at byte {pos}")
            byte = data[pos]
            pos += 1
            length |= (byte & 0x7F) << shift
            shift += 7
            if not byte & 0x80:
                break
        if pos + length > len(data):
            raise ValueError(f"{path}: message at byte {pos} claims {length} bytes, only {len(data) - pos} remain")
        yield data[pos:pos + length]
        pos += length


def write_requests(path: str | Path, requests: RequestSet) -> int:
    """Write ``requests`` as length-delimited messages; returns the number of messages."""
    n = 0
    with open(path, "wb") as out:
        for msg in requests.messages():
            payload = msg.SerializeToString()
            _write_varint(out, len(payload))
            out.write(payload)
            n += 1
    return n


def read_requests(path: str | Path, rpc: str) -> RequestSet:
    """Read a file written by :func:`write_requests` (or any tool writing length-delimited
    ``--rpc`` request messages); each message is checked to be a plausible request."""
    from google.protobuf.message import DecodeError  # noqa: PLC0415

    path = Path(path)
    cls = REQUEST_TYPES[rpc]
    items: list = []
    for index, payload in enumerate(_split_delimited(path.read_bytes(), path)):
        try:
            msg = cls.FromString(payload)
        except DecodeError as exc:
            raise ValueError(f"{path}: message {index} is not a {cls.__name__} ({exc})") from None
        if rpc == "TrackPose":
            kind = msg.WhichOneof("message")
            if kind == "start":
                items.append([msg])
            elif kind == "frame" and items:
                items[-1].append(msg)
            else:
                raise ValueError(f"{path}: message {index} must be a TrackPose start or a frame after one")
        elif (rpc == "RefinePose" and not msg.object_id) or (rpc == "RefinePoses" and not msg.objects):
            raise ValueError(f"{path}: message {index} is not a {cls.__name__} (no object)")
        else:
            items.append(msg)
    if not items:
        raise ValueError(f"{path}: holds no requests")
    return RequestSet(rpc, items)


def _image_payload(image: np.ndarray, encoding: str) -> np.ndarray | bytes:
    """RGB (H, W, 3) uint8 -> PNG/JPEG bytes, or the array itself for a raw image."""
    import cv2  # noqa: PLC0415

    if encoding == "raw":
        return image
    if encoding == "png":
        ext, params = ".png", [cv2.IMWRITE_PNG_COMPRESSION, 1]
    else:
        ext, params = ".jpg", [cv2.IMWRITE_JPEG_QUALITY, 90]
    ok, buf = cv2.imencode(ext, cv2.cvtColor(image, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise RuntimeError(f"could not encode a scene as {encoding}")
    return buf.tobytes()


def generate_requests(objects_dir: str | Path, rpc: str, scenes: int, iterations: int = 0,
                      objects_per_request: int = 3, track_frames: int = 4, encoding: str = "png",
                      seed: int = 0) -> RequestSet:
    """``scenes`` distinct requests from generated scenes of the catalog's objects (rendered
    once, up front, with one 640x480 renderer): a random object per RefinePose request,
    ``objects_per_request`` distinct objects per RefinePoses request, and per TrackPose
    stream one scene sent ``track_frames`` times (the server refines each frame from its
    previous result, which is the work of tracking a still object)."""
    from service.catalog import ObjectCatalog  # noqa: PLC0415
    from service.client import camera_message, image_message, pose_message  # noqa: PLC0415
    from service.rendering import Renderer  # noqa: PLC0415
    from service.scenes import HEIGHT, WIDTH, make_scene  # noqa: PLC0415

    catalog = ObjectCatalog(objects_dir)
    rng = np.random.default_rng(seed)
    items: list = []
    with Renderer(WIDTH, HEIGHT) as renderer:
        for _ in range(scenes):
            ids = None
            if rpc == "RefinePoses":
                k = min(objects_per_request, len(catalog.ids()))
                ids = [str(i) for i in rng.choice(catalog.ids(), size=k, replace=False)]
            scene = make_scene(catalog, renderer, rng, ids)
            image = image_message(_image_payload(scene.image, encoding))
            camera = camera_message(scene.K)
            if rpc == "RefinePose":
                items.append(pb.RefinePoseRequest(object_id=scene.object_ids[0], image=image, camera=camera,
                                                  initial_pose=pose_message(scene.poses_init[0]), iterations=iterations))
            elif rpc == "RefinePoses":
                objects = [pb.ObjectPose(object_id=o, initial_pose=pose_message(p))
                           for o, p in zip(scene.object_ids, scene.poses_init)]
                items.append(pb.RefinePosesRequest(image=image, camera=camera, objects=objects, iterations=iterations))
            else:
                start = pb.TrackPoseRequest(start=pb.TrackStart(object_id=scene.object_ids[0], camera=camera,
                                                                initial_pose=pose_message(scene.poses_init[0]),
                                                                iterations=iterations))
                frames = [pb.TrackPoseRequest(frame=pb.TrackFrame(image=image, frame_id=f)) for f in range(track_frames)]
                items.append([start, *frames])
    return RequestSet(rpc, items)


# ----------------------------------------------------------------------------- channels and calls


def open_channels(target: str, count: int, tls_ca: str = "", tls_cert: str = "", tls_key: str = "",
                  server_name: str = "", max_message_mb: int = 64) -> list[grpc.Channel]:
    """``count`` channels to ``target``, each with its own TCP connection (a local subchannel
    pool; gRPC Python otherwise shares one connection between channels to the same address)
    and without client retries, so the report shows what the server answered."""
    options = [("grpc.use_local_subchannel_pool", 1), ("grpc.enable_retries", 0),
               ("grpc.max_send_message_length", max_message_mb * 2**20),
               ("grpc.max_receive_message_length", max_message_mb * 2**20)]
    if server_name:
        options.append(("grpc.ssl_target_name_override", server_name))
    if not (tls_ca or tls_cert):
        return [grpc.insecure_channel(target, options=options) for _ in range(count)]
    creds = grpc.ssl_channel_credentials(
        root_certificates=Path(tls_ca).read_bytes() if tls_ca else None,
        private_key=Path(tls_key).read_bytes() if tls_key else None,
        certificate_chain=Path(tls_cert).read_bytes() if tls_cert else None)
    return [grpc.secure_channel(target, creds, options=options) for _ in range(count)]


class GrpcInvoker:
    """``invoke(i)`` sends request ``i % len(requests)`` on channel ``i % len(channels)`` and
    blocks until it is answered; failures raise ``grpc.RpcError``."""

    def __init__(self, requests: RequestSet, channels: Sequence[grpc.Channel], timeout_s: float) -> None:
        self.requests = requests
        self.stubs = [pb_grpc.PoseRefinerStub(c) for c in channels]
        self.timeout_s = timeout_s

    def __call__(self, i: int) -> None:
        stub = self.stubs[i % len(self.stubs)]
        item = self.requests.items[i % len(self.requests)]
        if self.requests.rpc == "RefinePose":
            stub.RefinePose(item, timeout=self.timeout_s)
        elif self.requests.rpc == "RefinePoses":
            stub.RefinePoses(item, timeout=self.timeout_s)
        else:
            for _ in stub.TrackPose(iter(item), timeout=self.timeout_s):
                pass


# ----------------------------------------------------------------------------- runner


@dataclass(frozen=True)
class LoadSpec:
    """How much load: ``rps`` 0 = closed loop; stop after ``total`` requests or
    ``duration_s`` seconds of sending, whichever comes first (0 = not set)."""

    concurrency: int = 4
    rps: float = 0.0
    total: int = 0
    duration_s: float = 0.0
    warmup: int = 0  # requests sent one by one before the measurement, not reported

    def __post_init__(self) -> None:
        if self.concurrency < 1:
            raise ValueError("concurrency must be >= 1")
        if self.rps < 0 or self.total < 0 or self.duration_s < 0:
            raise ValueError("rps, total and duration must be >= 0")


class ProgressLine:
    """Prints ``sent, done, rps, p50/p99 so far, errors`` every ``interval_s`` to ``stream``
    (rewriting one line on a terminal)."""

    def __init__(self, report: Report, stream: TextIO, interval_s: float = 1.0) -> None:
        self.report, self.stream, self.interval_s = report, stream, interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="loadtest-progress", daemon=True)
        self._tty = hasattr(stream, "isatty") and stream.isatty()
        self._last = (0.0, 0)

    def start(self) -> None:
        self._last = (time.perf_counter(), 0)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
        self.print_line(final=True)

    def _loop(self) -> None:
        while not self._stop.wait(self.interval_s):
            self.print_line()

    def print_line(self, final: bool = False) -> None:
        now = time.perf_counter()
        done, errors, p50, p99 = self.report.snapshot()
        t_last, done_last = self._last
        rate = (done - done_last) / max(now - t_last, 1e-9)
        self._last = (now, done)
        ms = lambda v: f"{1e3 * v:7.1f}" if math.isfinite(v) else "      -"
        elapsed = (now - self.report.start) if self.report.start else 0.0
        line = (f"[{elapsed:6.1f} s] sent {self.report.sent:6d}  done {done:6d}  rps {rate:6.1f}  "
                f"p50 {ms(p50)} ms  p99 {ms(p99)} ms  errors {errors}")
        if self._tty:
            self.stream.write("\r\033[K" + line + ("\n" if final else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


class LoadRunner:
    """Drives ``invoke`` under a :class:`LoadSpec` and fills a :class:`Report`.

    One scheduler thread issues request indices; a pool of ``concurrency`` threads runs the
    calls; a semaphore of ``concurrency`` slots bounds the calls in flight.  In open loop
    the scheduler waits for each request's due time ``t0 + i / rps`` and the latency clock
    starts at that due time even when a full cap made the send late.
    """

    def __init__(self, spec: LoadSpec, invoke: Callable[[int], None], report: Report,
                 progress: TextIO | None = None, progress_interval_s: float = 1.0) -> None:
        self.spec, self.invoke, self.report = spec, invoke, report
        self.progress = ProgressLine(report, progress, progress_interval_s) if progress is not None else None
        self._slots = threading.Semaphore(spec.concurrency)
        total = spec.total or (0 if spec.duration_s else DEFAULT_TOTAL)
        self._total = total

    def _more(self, i: int, elapsed_s: float) -> bool:
        if self._total and i >= self._total:
            return False
        return not self.spec.duration_s or elapsed_s < self.spec.duration_s

    def _call(self, i: int, start: float) -> None:
        code, message = "OK", ""
        try:
            self.invoke(i)
        except grpc.RpcError as exc:  # what gRPC raises is also a grpc.Call with code() and details()
            status = exc.code() if callable(getattr(exc, "code", None)) else None
            code = status.name if status is not None else "UNKNOWN"
            message = exc.details() if callable(getattr(exc, "details", None)) else str(exc)
        except Exception as exc:  # noqa: BLE001 - a client-side fault is reported, not fatal
            code, message = "CLIENT_ERROR", f"{type(exc).__name__}: {exc}"
        finally:
            latency = time.perf_counter() - start
            self.report.record(latency, code, message or "")
            self._slots.release()

    def run(self) -> Report:
        for i in range(self.spec.warmup):
            try:
                self.invoke(i)
            except grpc.RpcError:
                pass  # warm-up outcomes are not reported
        report = self.report
        with ThreadPoolExecutor(max_workers=self.spec.concurrency, thread_name_prefix="loadtest") as pool:
            report.start = time.perf_counter()
            if self.progress:
                self.progress.start()
            try:
                self._schedule(pool)
            except KeyboardInterrupt:  # Ctrl-C: stop sending, let in-flight calls answer, report
                print("\ninterrupted: waiting for the calls in flight", file=sys.stderr)
        report.end = time.perf_counter()
        if self.progress:
            self.progress.stop()
        return report

    def _schedule(self, pool: ThreadPoolExecutor) -> None:
        rps, report = self.spec.rps, self.report
        for i in itertools.count():
            if rps:
                due = report.start + i / rps
                if not self._more(i, due - report.start):
                    break
                delay = due - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                self._slots.acquire()
                start = due
                report.max_send_lag_s = max(report.max_send_lag_s, time.perf_counter() - due)
            else:
                self._slots.acquire()
                start = time.perf_counter()
                if not self._more(i, start - report.start):
                    self._slots.release()
                    break
            report.sent += 1
            report.last_send = time.perf_counter()
            pool.submit(self._call, i, start)


def run_load(requests: RequestSet, channels: Sequence[grpc.Channel], spec: LoadSpec, timeout_s: float = 10.0,
             progress: TextIO | None = None) -> Report:
    """Load-test with ``requests`` over ``channels`` (the programmatic entry, used by
    ``gmflow bench service``)."""
    report = Report(requests.rpc, spec.concurrency, len(channels), spec.rps)
    return LoadRunner(spec, GrpcInvoker(requests, channels, timeout_s), report, progress).run()


# ----------------------------------------------------------------------------- CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Flags beyond the client ones (--target, TLS, --timeout) that ``service.cli`` adds."""
    from service.config import ServerConfig  # noqa: PLC0415

    load = p.add_argument_group("load")
    load.add_argument("--rpc", choices=RPCS, default="RefinePose")
    load.add_argument("-c", "--concurrency", type=int, default=4,
                      help="closed loop: concurrent callers; open loop: the most calls in flight")
    load.add_argument("--rps", type=float, default=0.0, help="open-loop rate in requests/s (0 = closed loop)")
    load.add_argument("-n", "--total", type=int, default=0,
                      help=f"requests to send (default {DEFAULT_TOTAL} unless --duration is given)")
    load.add_argument("-z", "--duration", type=float, default=0.0, help="seconds to send for")
    load.add_argument("--connections", type=int, default=1, help="channels (TCP connections), used round-robin")
    load.add_argument("--warmup", type=int, default=0, help="requests sent one by one first, not reported")
    req = p.add_argument_group("requests")
    req.add_argument("--iterations", type=int, default=None,
                     help="refinement steps per request (default: server default; a recorded file keeps its own)")
    req.add_argument("--passes", type=int, default=None,
                     help="render-and-refine passes per RefinePose(s) request (default: server default)")
    req.add_argument("--polish-iterations", type=int, default=None,
                     help="classical polish iterations per RefinePose(s) request or TrackPose frame "
                          "(default: server default)")
    req.add_argument("--objects", default=ServerConfig().objects, help="objects folder the scenes are made from")
    req.add_argument("--scenes", type=int, default=8, help="distinct generated scenes, reused round-robin")
    req.add_argument("--objects-per-request", type=int, default=3, help="objects per RefinePoses request")
    req.add_argument("--track-frames", type=int, default=4, help="frames per TrackPose stream")
    req.add_argument("--encoding", choices=("png", "jpeg", "raw"), default="png", help="image encoding of generated scenes")
    req.add_argument("--seed", type=int, default=0)
    req.add_argument("--requests-file", default="", help="replay requests recorded with --record (length-delimited)")
    req.add_argument("--record", default="", help="write the requests used to this file (replay with --requests-file)")
    out = p.add_argument_group("output")
    out.add_argument("--json", default="", help="write the report as JSON here")
    out.add_argument("--no-progress", action="store_true", help="no live progress line on stderr")


def requests_from(args: argparse.Namespace) -> RequestSet:
    if args.requests_file:
        requests = read_requests(args.requests_file, args.rpc)
        requests = requests.with_iterations(args.iterations) if args.iterations is not None else requests
    else:
        requests = generate_requests(args.objects, args.rpc, args.scenes, args.iterations or 0,
                                     args.objects_per_request, args.track_frames, args.encoding, args.seed)
    return requests.with_passes(args.passes, args.polish_iterations)


def run_loadtest(args: argparse.Namespace) -> int:
    try:
        spec = LoadSpec(args.concurrency, args.rps, args.total, args.duration, args.warmup)
        if args.connections < 1:
            raise ValueError("connections must be >= 1")
        t0 = time.perf_counter()
        requests = requests_from(args)
    except (ValueError, OSError) as exc:
        print(f"loadtest: {exc}", file=sys.stderr)
        return 2
    print(f"{len(requests)} distinct {args.rpc} requests ready in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    if args.record:
        n = write_requests(args.record, requests)
        print(f"recorded {n} messages to {args.record}", file=sys.stderr)
    channels = open_channels(args.target, args.connections, args.tls_ca, args.tls_cert, args.tls_key, args.server_name)
    try:
        report = run_load(requests, channels, spec, args.timeout, None if args.no_progress else sys.stderr)
    finally:
        for channel in channels:
            channel.close()
    print(report.format_text())
    if args.json:
        Path(args.json).write_text(json.dumps(report.to_dict(), indent=1) + "\n")
    return 0
