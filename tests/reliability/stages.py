"""The five stages of the long reliability run, each against real ``gmflow serve`` subprocesses
(tests/support.py's ServerProcess) with the strategies, load loops and Envoy fleet the test suite
uses at small scale.  Each stage returns its figures and its checks (value against bound)."""

from __future__ import annotations

import itertools
import signal
import statistics
import subprocess
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import grpc
import numpy as np
from grpc_health.v1 import health_pb2
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

from gmflow.v1 import refiner_pb2 as pb
from gmflow.v1 import refiner_pb2_grpc as pb_grpc
from service.catalog import ObjectCatalog
from service.client import camera_message, image_message, pose_array, pose_message
from service.config import ServerConfig
from tests import test_envoy, test_fuzz, test_overload
from tests.reliability.meshes import LARGE_OBJECTS, write_soak_objects
from tests.support import DEMO_OBJECTS, ServerProcess, make_scenes, refine_request, scrape_metrics, wait_until

SERVING = health_pb2.HealthCheckResponse.SERVING
OK, EXHAUSTED = grpc.StatusCode.OK, grpc.StatusCode.RESOURCE_EXHAUSTED
DEFAULTS = ServerConfig()  # the admission and grace defaults every stage runs with
CALL_TIMEOUT_S = 30.0
EXIT_SLACK_S = 2.0  # SIGTERM: past the grace, the process closes its listeners and renderers


# ----------------------------------------------------------------------------- results


@dataclass
class StageResult:
    name: str
    figures: dict = field(default_factory=dict)  # in the report's text and its JSON
    checks: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    series: dict = field(default_factory=dict)  # long samplings: in the JSON only

    def check(self, what: str, value: object, bound: str, passed: bool) -> None:
        self.checks.append({"what": what, "value": value, "bound": bound, "passed": bool(passed)})

    @property
    def passed(self) -> bool:
        return bool(self.checks) and all(c["passed"] for c in self.checks)

    def as_dict(self) -> dict:
        return {"name": self.name, "passed": self.passed, "seconds": round(self.seconds, 1), "figures": self.figures,
                "checks": self.checks, "series": self.series}


def admission_gauges(server: ServerProcess) -> tuple[float, float]:
    m = scrape_metrics(server.metrics_url)
    return m.value("gmflow_requests_in_flight"), m.value("gmflow_requests_queued")


def thinned(curve: dict, points: int) -> dict:
    """About ``points`` entries of ``curve`` (first and last kept), for a readable report."""
    keys = list(curve)
    step = max(1, (len(keys) - 1) // max(points - 1, 1))
    kept = keys[::step] + ([keys[-1]] if (len(keys) - 1) % step else [])
    return {k: curve[k] for k in kept}


def percentile(values: list[float], q: float) -> float:
    return round(float(np.percentile(values, q)), 4) if values else float("nan")


class HealthMonitor:
    """Health.Check on the serving port every ``interval_s`` in a background thread: every
    answer that was not SERVING (a status or an error) is kept."""

    def __init__(self, server: ServerProcess, interval_s: float = 0.5) -> None:
        self.server, self.interval_s = server, interval_s
        self.checks = 0
        self.not_serving: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                status = self.server.health(timeout_s=5.0)
                answer = "SERVING" if status == SERVING else health_pb2.HealthCheckResponse.ServingStatus.Name(status)
            except grpc.RpcError as err:
                answer = err.code().name
            self.checks += 1
            if answer != "SERVING":
                self.not_serving.append(answer)

    def __enter__(self) -> "HealthMonitor":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(10)


# ----------------------------------------------------------------------------- 1. fuzzing

# The mix of tests/test_fuzz.py (150 RefinePose, 40 RefinePoses, 30 TrackPose, 80 wire of 300).
FUZZ_MIX = {"RefinePose": 150, "RefinePoses": 40, "TrackPose": 30, "wire": 80}


def fuzz_counts(total: int) -> dict[str, int]:
    """``total`` fuzzed calls split as the test suite splits its 300 (at least one of each)."""
    weight = sum(FUZZ_MIX.values())
    return {kind: max(1, round(total * share / weight)) for kind, share in FUZZ_MIX.items()}


class FuzzTally:
    """Outcomes of the fuzzed calls, and the exactness check run after every ``exact_every``."""

    def __init__(self, server: ServerProcess, stub, valid: test_fuzz.ValidCase, baseline: np.ndarray,
                 exact_every: int) -> None:
        self.server, self.stub, self.valid, self.baseline = server, stub, valid, baseline
        self.exact_every = exact_every
        self.codes: Counter = Counter()
        self.undocumented: list[str] = []
        self.exact_checks = 0
        self.inexact: list[str] = []

    def record(self, kind: str, call) -> None:
        try:
            code = test_fuzz.outcome_of(call)  # raises AssertionError on an undocumented answer
            self.codes[f"{kind} {code.name}"] += 1
        except AssertionError as err:
            self.codes[f"{kind} UNDOCUMENTED"] += 1
            self.undocumented.append(f"{kind}: {err}")
        if sum(self.codes.values()) % self.exact_every == 0:
            self.check_exact()

    def check_exact(self) -> None:
        """The next valid call gives exactly the pose it gave before any fuzzing."""
        self.exact_checks += 1
        try:
            pose = pose_array(self.stub.RefinePose(self.valid.request(), timeout=test_fuzz.CALL_DEADLINE_S).pose)
            if not np.allclose(pose, self.baseline, rtol=0, atol=1e-9):
                self.inexact.append(f"after {sum(self.codes.values())} calls: max diff "
                                    f"{np.abs(pose - self.baseline).max():.3g}")
        except grpc.RpcError as err:
            self.inexact.append(f"after {sum(self.codes.values())} calls: {err.code().name} {err.details()}")


def fuzz_settings(examples: int) -> settings:
    # Generation only: a bad answer is counted, not shrunk, so the run goes on and reports all.
    return settings(test_fuzz.FUZZ_SETTINGS, max_examples=examples, phases=[Phase.generate])


def run_fuzz_kind(kind: str, examples: int, tally: FuzzTally, channel: grpc.Channel) -> None:
    valid, stub = tally.valid, tally.stub
    if kind == "RefinePose":
        @fuzz_settings(examples)
        @given(request=test_fuzz.refine_pose_requests(valid))
        def fuzz(request):
            tally.record(kind, lambda: stub.RefinePose(request, timeout=test_fuzz.CALL_DEADLINE_S))
    elif kind == "RefinePoses":
        @fuzz_settings(examples)
        @given(request=test_fuzz.refine_poses_requests(valid))
        def fuzz(request):
            tally.record(kind, lambda: stub.RefinePoses(request, timeout=test_fuzz.CALL_DEADLINE_S))
    elif kind == "TrackPose":
        @fuzz_settings(examples)
        @given(messages=test_fuzz.track_streams(valid))
        def fuzz(messages):
            tally.record(kind, lambda: list(stub.TrackPose(iter(messages), timeout=test_fuzz.CALL_DEADLINE_S)))
    else:
        methods = {name: (channel.stream_stream(name) if streaming else channel.unary_unary(name))
                   for name, streaming in test_fuzz.METHODS.items()}

        @fuzz_settings(examples)
        @given(method=st.sampled_from(sorted(test_fuzz.METHODS)),
               payloads=st.lists(test_fuzz.wire_payloads(valid), min_size=1, max_size=3))
        def fuzz(method, payloads):
            if test_fuzz.METHODS[method]:
                tally.record(kind, lambda: list(methods[method](iter(payloads), timeout=test_fuzz.CALL_DEADLINE_S)))
            else:
                tally.record(kind, lambda: methods[method](payloads[0], timeout=test_fuzz.CALL_DEADLINE_S))
    fuzz()


def fuzz_stage(total_calls: int, exact_every: int = 500) -> StageResult:
    result = StageResult("fuzz")
    catalog = ObjectCatalog(DEMO_OBJECTS)
    valid = test_fuzz.ValidCase(make_scenes(catalog, 1, seed=41)[0])
    counts = fuzz_counts(total_calls)
    with ServerProcess(workers=DEFAULTS.workers, queue_size=DEFAULTS.queue_size) as server:
        with server.channel() as channel, HealthMonitor(server) as health:
            stub = pb_grpc.PoseRefinerStub(channel)
            baseline = pose_array(stub.RefinePose(valid.request(), timeout=test_fuzz.CALL_DEADLINE_S).pose)
            tally = FuzzTally(server, stub, valid, baseline, exact_every)
            for kind, examples in counts.items():
                run_fuzz_kind(kind, examples, tally, channel)
            tally.check_exact()  # after the last fuzzed call too
        handled = scrape_metrics(server.metrics_url).value("grpc_server_handled_total")
        alive = server.proc.poll() is None
    calls = sum(tally.codes.values())
    result.figures = {"calls": calls, "by_kind_and_code": dict(sorted(tally.codes.items())),
                      "health_checks": health.checks, "exact_checks": tally.exact_checks,
                      "handled_total_metric": handled, "undocumented_examples": tally.undocumented[:5],
                      "inexact_examples": tally.inexact[:5]}
    result.check("fuzzed calls", calls, f">= {total_calls}", calls >= total_calls)
    result.check("answers outside the documented codes", len(tally.undocumented), "0", not tally.undocumented)
    result.check("health answers not SERVING during the run", len(health.not_serving), f"0 of {health.checks}",
                 not health.not_serving and health.checks > 0)
    result.check("valid calls after fuzzing that were not exact", len(tally.inexact),
                 f"0 of {tally.exact_checks}", not tally.inexact)
    result.check("server process alive, every call counted", f"alive {alive}, handled {handled:.0f}",
                 f"alive, handled >= {calls}", alive and handled >= calls)
    return result


# ----------------------------------------------------------------------------- 2. overload


def overload_stage(duration_s: float, callers: int) -> StageResult:
    """``callers`` closed-loop clients against the default admission (workers + queue)."""
    result = StageResult("overload")
    catalog = ObjectCatalog(DEMO_OBJECTS)
    request = refine_request(make_scenes(catalog, 1, seed=51)[0])
    workers, queue = DEFAULTS.workers, DEFAULTS.queue_size
    with ServerProcess(workers=workers, queue_size=queue) as server:
        with server.channel() as channel:
            stub = pb_grpc.PoseRefinerStub(channel)
            load = test_overload.ClosedLoop(stub, request, callers).start()
            peak_in_flight = peak_queued = 0.0
            end = time.monotonic() + duration_s
            while time.monotonic() < end:  # admission from the server's side meanwhile
                in_flight, queued = admission_gauges(server)
                peak_in_flight, peak_queued = max(peak_in_flight, in_flight), max(peak_queued, queued)
                time.sleep(0.1)
            calls = load.stop()
            drained = wait_until(lambda: admission_gauges(server) == (0.0, 0.0), 60, "admission to drain")
            health_after = server.health()
            stub.RefinePose(request, timeout=test_overload.DEADLINE_S)
    codes = Counter(c.code.name for c in calls)
    admitted = [c.latency for c in calls if c.code == OK]
    latest = max((c.latency for c in calls), default=0.0)
    result.figures = {"callers": callers, "capacity": workers + queue, "seconds": duration_s, "calls": len(calls),
                      "codes": dict(codes), "admitted_per_s": round(len(admitted) / duration_s, 2),
                      "admitted_latency_p50_s": percentile(admitted, 50),
                      "admitted_latency_p99_s": percentile(admitted, 99), "slowest_call_s": round(latest, 3),
                      "peak_in_flight": peak_in_flight, "peak_queued": peak_queued}
    result.check("calls answered other than OK / RESOURCE_EXHAUSTED", sum(codes[k] for k in codes
                 if k not in ("OK", "RESOURCE_EXHAUSTED")), "0", set(codes) <= {"OK", "RESOURCE_EXHAUSTED"})
    result.check("both answers seen", f"{codes['OK']} OK, {codes['RESOURCE_EXHAUSTED']} refused", "> 0 each",
                 codes["OK"] > 0 and codes["RESOURCE_EXHAUSTED"] > 0)
    result.check("slowest call (s)", round(latest, 3), f"< deadline {test_overload.DEADLINE_S} s",
                 latest < test_overload.DEADLINE_S)
    result.check("peak in flight / queued", f"{peak_in_flight:.0f} / {peak_queued:.0f}", f"<= {workers} / {queue}",
                 peak_in_flight <= workers and peak_queued <= queue)
    result.check("afterwards: admission drained, SERVING, a call served", f"{drained}, "
                 f"{health_pb2.HealthCheckResponse.ServingStatus.Name(health_after)}", "True, SERVING",
                 drained and health_after == SERVING)
    return result


# ----------------------------------------------------------------------------- 3. SIGTERM


def sigterm_round(request, callers: int) -> dict:
    """One server filled to its admission bounds, then SIGTERM: what became of every call."""
    workers, queue, grace = DEFAULTS.workers, DEFAULTS.queue_size, DEFAULTS.grace_s
    with ServerProcess(workers=workers, queue_size=queue) as server:
        with server.channel() as channel:
            load = test_overload.ClosedLoop(pb_grpc.PoseRefinerStub(channel), request, callers).start()
            wait_until(lambda: load.count(OK) >= 3, 120, "the load to run")
            wait_until(lambda: admission_gauges(server) == (workers, queue), 60, "admission full")
            t_signal = time.monotonic()
            server.signal(signal.SIGTERM)
            calls = load.join(grace + 30)  # every client ends: on UNAVAILABLE, once refused
            try:
                exit_code = server.proc.wait(grace + 10)
            except subprocess.TimeoutExpired:
                exit_code = None  # still running: reported, then killed on leaving the block
            exit_after = time.monotonic() - t_signal
            log = server.log()
    lost = test_overload.lost_at_sigterm(calls, t_signal)
    return {"calls": len(calls), "completed_in_drain": sum(c.code == OK and c.end > t_signal for c in calls),
            "codes": dict(Counter(c.code.name for c in calls)), "lost": lost[:5], "lost_count": len(lost),
            "exit_code": exit_code, "exit_after_s": round(exit_after, 2), "drain_s": drain_seconds(log),
            "grace_s": grace}


def drain_seconds(log: str) -> float | None:
    """From the server's "draining" line to its "stopped" line (log timestamps, milliseconds)."""
    def stamp(line: str) -> datetime | None:
        try:
            return datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f")
        except ValueError:
            return None

    signalled = None
    for line in log.splitlines():
        if signalled is None and ": draining (grace" in line:
            signalled = stamp(line)
        elif signalled is not None and line.rstrip().endswith("] stopped") and (stopped := stamp(line)):
            return round((stopped - signalled).total_seconds(), 2)
    return None


def sigterm_stage(rounds: int, callers: int) -> StageResult:
    result = StageResult("sigterm")
    catalog = ObjectCatalog(DEMO_OBJECTS)
    request = refine_request(make_scenes(catalog, 1, seed=51)[0])
    outcomes = [sigterm_round(request, callers) for _ in range(rounds)]
    result.figures = {"rounds": outcomes, "callers": callers}
    grace = DEFAULTS.grace_s
    result.check("admitted calls lost", sum(o["lost_count"] for o in outcomes), f"0 in {rounds} rounds",
                 all(o["lost_count"] == 0 for o in outcomes))
    result.check("calls completed during the drain", [o["completed_in_drain"] for o in outcomes], "> 0 each round",
                 all(o["completed_in_drain"] > 0 for o in outcomes))
    result.check("exit codes", [o["exit_code"] for o in outcomes], "0", all(o["exit_code"] == 0 for o in outcomes))
    # The grace is what the calls get; the process then closes (tests/test_overload.py's bound).
    result.check("exit after SIGTERM (s)", [o["exit_after_s"] for o in outcomes],
                 f"< grace {grace} s + {EXIT_SLACK_S} s to close", all(o["exit_after_s"] < grace + EXIT_SLACK_S
                                                                       for o in outcomes))
    return result


# ----------------------------------------------------------------------------- 4. soak


def soak_workload(catalog: ObjectCatalog, large_ids: list[str]) -> list[tuple[str, object]]:
    """One request per kind and object, cycled: a refinement of every object (demo and large), a
    batched demo + large pair, a short track of a large object, two passes with the polish on a
    large object, and a refused request."""
    kinds: list[tuple[str, object]] = []
    for i, object_id in enumerate(catalog.ids()):
        (scene,) = make_scenes(catalog, 1, seed=61 + i, object_ids=[object_id])
        kinds.append(("RefinePose", refine_request(scene)))
    pair = make_scenes(catalog, 1, seed=67, object_ids=["2", large_ids[0]])[0]
    kinds.append(("RefinePoses", pb.RefinePosesRequest(
        image=image_message(pair.image), camera=camera_message(pair.K),
        objects=[pb.ObjectPose(object_id=o, initial_pose=pose_message(p)) for o, p in zip(pair.object_ids,
                                                                                           pair.poses_init)])))
    (track,) = make_scenes(catalog, 1, seed=71, object_ids=[large_ids[-1]])
    start = pb.TrackPoseRequest(start=pb.TrackStart(object_id=track.object_ids[0], camera=camera_message(track.K),
                                                    initial_pose=pose_message(track.poses_init[0])))
    frames = [pb.TrackPoseRequest(frame=pb.TrackFrame(image=image_message(track.image), frame_id=i)) for i in range(2)]
    kinds.append(("TrackPose", [start, *frames]))
    (polished,) = make_scenes(catalog, 1, seed=73, object_ids=[large_ids[1]])
    kinds.append(("Polished", refine_request(polished, passes=2, polish_iterations=1)))
    bad = refine_request(make_scenes(catalog, 1, seed=79, object_ids=["1"])[0])
    bad.initial_pose.rotation[0] = 3.0
    kinds.append(("Refused", bad))
    return kinds


def soak_call(stub, kind: str, request) -> float | None:
    """One call of the workload, checked; the server-side total (ms) of a single refinement."""
    if kind == "RefinePose":
        return stub.RefinePose(request, timeout=CALL_TIMEOUT_S).timings.total_ms
    if kind == "RefinePoses":
        assert len(stub.RefinePoses(request, timeout=CALL_TIMEOUT_S).results) == 2
    elif kind == "TrackPose":
        assert len(list(stub.TrackPose(iter(request), timeout=CALL_TIMEOUT_S))) == 2
    elif kind == "Polished":
        resp = stub.RefinePose(request, timeout=CALL_TIMEOUT_S)
        assert resp.passes_run == 2 and resp.timings.polish_ms > 0
    else:
        try:
            stub.RefinePose(request, timeout=CALL_TIMEOUT_S)
        except grpc.RpcError as err:
            assert err.code() == grpc.StatusCode.INVALID_ARGUMENT, err.code()
        else:
            raise AssertionError("the refused request was served")
    return None


@dataclass(frozen=True)
class Sample:
    done: int
    rss_mb: float
    renderers: float
    cache_mb: float
    cache_misses: float


class Soak:
    """``total`` calls of the workload from ``clients`` threads, sampled every ``every`` calls."""

    def __init__(self, server: ServerProcess, stub, workload, total: int, warmup: int, clients: int,
                 every: int) -> None:
        self.server, self.stub, self.workload = server, stub, workload
        self.total, self.warmup, self.clients, self.every = total, warmup, clients, every
        self.order = itertools.cycle(range(len(workload)))
        self.lock = threading.Lock()
        self.done = 0
        self.failures: list[str] = []
        self.samples: dict[int, Sample] = {}
        self.latency_ms: dict[str, list[float]] = {}

    def sample(self, at: int) -> None:
        m = scrape_metrics(self.server.metrics_url)
        self.samples[at] = Sample(at, self.server.rss_bytes() / 2**20, m.value("gmflow_renderers"),
                                  m.value("gmflow_mesh_cache_bytes") / 2**20, m.value("gmflow_mesh_cache_misses_total"))

    def _next(self) -> tuple[int, int] | None:
        with self.lock:
            if self.done >= self.total or self.failures:
                return None
            self.done += 1
            return self.done, next(self.order)

    def _client(self) -> None:
        while (job := self._next()) is not None:
            at, index = job
            kind, request = self.workload[index]
            try:
                total_ms = soak_call(self.stub, kind, request)
                if total_ms is not None:
                    with self.lock:
                        self.latency_ms.setdefault(request.object_id, []).append(total_ms)
            except (AssertionError, grpc.RpcError) as exc:
                with self.lock:
                    self.failures.append(f"call {at} ({kind}): {exc!r}")
            if at % self.every == 0 or at == self.warmup:
                self.sample(at)

    def run(self) -> None:
        threads = [threading.Thread(target=self._client) for _ in range(self.clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        self.sample(self.total + 1)  # after the last call


def soak_stage(total_calls: int, warmup_calls: int = 200, clients: int = 2) -> StageResult:
    result = StageResult("soak")
    workers, queue = DEFAULTS.workers, DEFAULTS.queue_size
    with tempfile.TemporaryDirectory(prefix="gmflow-soak-") as tmp:
        folder = Path(tmp) / "objects"
        ids = write_soak_objects(folder, DEMO_OBJECTS)
        large_ids = [str(spec.object_id) for spec in LARGE_OBJECTS]
        catalog = ObjectCatalog(folder)
        workload = soak_workload(catalog, large_ids)
        # The warm-up ends once every mesh was loaded (one cycle of the workload) and 200 calls.
        warmup = max(warmup_calls, len(workload))
        with ServerProcess(objects=folder, workers=workers, queue_size=queue) as server:
            with server.channel() as channel:
                soak = Soak(server, pb_grpc.PoseRefinerStub(channel), workload, total_calls, warmup, clients,
                            every=max(total_calls // 100, 1))
                soak.run()
                health = server.health()
                metrics = scrape_metrics(server.metrics_url)
        faces = {object_id: catalog.get(object_id).face_count for object_id in ids}
    samples = sorted(soak.samples.values(), key=lambda s: s.done)
    result.series = {"samples": [vars(s) for s in samples]}
    warm, end = soak.samples[warmup], soak.samples[total_calls + 1]
    growth = 100.0 * (end.rss_mb - warm.rss_mb) / warm.rss_mb
    renderer_bound = 3 * workers  # per compute thread, a pool each: refine, polish, templates
    renderers_max = max(s.renderers for s in soak.samples.values())
    misses = metrics.value("gmflow_mesh_cache_misses_total")
    result.figures = {
        "calls": soak.done, "clients": clients, "warmup_calls": warmup, "objects": len(ids),
        "large_objects": {str(s.object_id): {"faces": faces[str(s.object_id)], "texture": list(s.texture_size)}
                          for s in LARGE_OBJECTS},
        "rss_mb_warm": round(warm.rss_mb, 1), "rss_mb_end": round(end.rss_mb, 1), "rss_growth_pct": round(growth, 2),
        "rss_mb_by_calls": thinned({s.done: round(s.rss_mb, 1) for s in samples}, 11),
        "renderers_warm": warm.renderers, "renderers_max": renderers_max, "renderer_bound": renderer_bound,
        "mesh_cache_mb_warm": round(warm.cache_mb, 1), "mesh_cache_mb_end": round(end.cache_mb, 1),
        "mesh_cache_misses": misses,
        "refine_median_ms": {k: round(statistics.median(v), 1) for k, v in sorted(soak.latency_ms.items(),
                                                                                  key=lambda kv: int(kv[0]))},
        "failures": soak.failures[:5],
    }
    result.check("failed calls", len(soak.failures), "0", not soak.failures and soak.done == total_calls)
    result.check("resident memory growth after warm-up (%)", round(growth, 2), "< 5", growth < 5.0)
    result.check("renderers (max)", renderers_max, f"<= {renderer_bound}", renderers_max <= renderer_bound)
    result.check("meshes loaded (cache misses)", misses, f"== {len(ids)}: each once", misses == len(ids)
                 and warm.cache_misses == len(ids))
    result.check("mesh cache MB, warm-up to end", f"{warm.cache_mb:.1f} -> {end.cache_mb:.1f}", "unchanged",
                 warm.cache_mb == end.cache_mb)
    result.check("health at the end", health_pb2.HealthCheckResponse.ServingStatus.Name(health), "SERVING",
                 health == SERVING)
    return result


# ----------------------------------------------------------------------------- 5. Envoy


def start_fleet(servers: list[ServerProcess], tmp: Path) -> test_envoy.Fleet:
    """``servers`` started and SERVING, and an Envoy rendered for them in front."""
    for server in servers:  # load the models at once
        server.start(wait_serving=False)
    for server in servers:
        server.wait_health(SERVING, timeout_s=180)
    config = tmp / "envoy.yaml"
    rendered = test_envoy.render_envoy(*test_envoy.static_fleet_args([s.target for s in servers],
                                                                      [s.health_port for s in servers]), output=config)
    assert rendered.returncode == 0, rendered.stderr
    envoy = test_envoy.EnvoyProcess(config, tmp).start()
    try:
        return test_envoy.Fleet(servers, envoy)  # asks Envoy's admin for its listener
    except BaseException:
        envoy.stop()
        raise


def envoy_kill_stage(calls: int, replicas: int) -> StageResult:
    result = StageResult("envoy_kill")
    catalog = ObjectCatalog(DEMO_OBJECTS)
    requests = [refine_request(scene, iterations=1) for scene in make_scenes(catalog, 4, seed=11)]
    # Compose's replicas: the default admission, one ORT thread each.
    servers = [ServerProcess(workers=DEFAULTS.workers, queue_size=DEFAULTS.queue_size, ort_threads=1)
               for _ in range(replicas)]
    with tempfile.TemporaryDirectory(prefix="gmflow-envoy-") as tmp:
        fleet = None
        try:
            fleet = start_fleet(servers, Path(tmp))
            wait_until(lambda: fleet.envoy.healthy_hosts() == replicas, 60, "every replica healthy in Envoy")
            victim, survivors = fleet.replicas[0], fleet.replicas[1:]
            before = [fleet.handled(s) for s in survivors]
            warmed = threading.Event()
            outcome: dict[str, Counter] = {}

            def load() -> None:
                outcome["codes"] = test_envoy.send_through(fleet.target, requests, calls,
                                                           on_done=lambda done: done >= calls // 5 and warmed.set())

            runner = threading.Thread(target=load)
            runner.start()
            assert warmed.wait(300), "the run never got going"
            # Killed while computing a call, so that call has to be retried elsewhere.
            wait_until(lambda: scrape_metrics(victim.metrics_url).value("gmflow_requests_in_flight") >= 1, 60,
                       "a call in flight on the victim")
            victim.proc.kill()
            runner.join(900)
            assert not runner.is_alive(), "the load never finished"
            retries = fleet.envoy.counter("cluster.refiner.upstream_rq_retry")
            unhealthy = wait_until(lambda: fleet.envoy.healthy_hosts() == replicas - 1, 60,
                                   "Envoy to mark the killed replica unhealthy")
            served_after = [fleet.handled(s) - b for s, b in zip(survivors, before)]
        finally:
            if fleet is not None:
                fleet.envoy.stop()
            for server in servers:
                server.stop()
    codes = outcome["codes"]
    ok = codes.get("OK", 0)
    result.figures = {"replicas": replicas, "calls": calls, "codes": {k: v for k, v in codes.items() if ":" not in k},
                      "failures": {k: v for k, v in codes.items() if ":" in k}, "envoy_retries": retries,
                      "served_by_survivors": served_after}
    result.check("calls lost (not OK)", calls - ok, f"0 of {calls}", ok == calls)
    result.check("Envoy retried the killed replica's calls", retries, "> 0", retries > 0)
    result.check("killed replica taken out of rotation", unhealthy, "True", bool(unhealthy))
    return result
