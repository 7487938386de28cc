"""The load tester (``gmflow loadtest``): its statistics, its request files, its open-loop
timing, and real runs against a live server."""

from __future__ import annotations

import json
import math
import re
import time
import urllib.request

import grpc
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from prometheus_client.parser import text_string_to_metric_families

from gmflow.v1 import refiner_pb2 as pb
from service.cli import main as cli_main
from service.loadtest import (PERCENTILES, LatencyHistogram, LoadRunner, LoadSpec, Report, RequestSet,
                              generate_requests, open_channels, read_requests, run_load, write_requests)
from tests.support import DEMO_OBJECTS

# ----------------------------------------------------------------------------- histogram


def _filled(values) -> LatencyHistogram:
    hist = LatencyHistogram()
    for v in values:
        hist.record(float(v))
    return hist


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(min_value=1e-5, max_value=100.0), min_size=1, max_size=300))
def test_percentiles_within_precision_of_numpy(values):
    hist = _filled(values)
    qs = [0.0, 1.0, *PERCENTILES, 100.0]
    expected = np.percentile(values, qs)
    for q, got, want in zip(qs, hist.percentiles(qs), expected):
        assert abs(got - want) <= hist.precision * want * (1 + 1e-9) + 1e-15, (q, got, want)
    assert hist.count == len(values)
    assert hist.min == min(values) and hist.max == max(values)
    assert math.isclose(hist.mean, float(np.mean(values)), rel_tol=1e-9)


@pytest.mark.parametrize("dist", ["lognormal", "bimodal", "constant"])
def test_percentiles_of_latency_like_samples(dist):
    rng = np.random.default_rng(1)
    values = {"lognormal": rng.lognormal(np.log(0.04), 0.6, 20000),
              "bimodal": np.concatenate([rng.normal(0.02, 0.002, 9000), rng.normal(0.5, 0.05, 1000)]).clip(1e-4),
              "constant": np.full(500, 0.0375)}[dist]
    hist = _filled(values)
    np.testing.assert_allclose(hist.percentiles(PERCENTILES), np.percentile(values, PERCENTILES), rtol=hist.precision)
    if dist == "constant":
        assert hist.percentiles(PERCENTILES) == [0.0375] * len(PERCENTILES)


def test_display_bins_cover_every_sample_in_order():
    values = np.random.default_rng(2).lognormal(np.log(0.05), 1.0, 5000)
    bins = _filled(values).bins(max_bins=12)
    assert 1 < len(bins) <= 12
    assert sum(n for _, n in bins) == len(values)
    edges = [edge for edge, _ in bins]
    assert edges == sorted(edges) and edges[-1] == values.max()
    for lower, (upper, n) in zip([0.0, *edges], bins):  # bins are runs of whole buckets: exact counts
        assert n == int(((values >= lower) & (values < upper)).sum()) + (upper == values.max())


def test_empty_histogram_reports_nothing():
    hist = LatencyHistogram()
    assert all(math.isnan(v) for v in hist.percentiles(PERCENTILES))
    assert hist.bins() == [] and math.isnan(hist.mean)


# ----------------------------------------------------------------------------- request files


def _request(object_id: str, payload_bytes: int) -> pb.RefinePoseRequest:
    return pb.RefinePoseRequest(object_id=object_id, image=pb.Image(encoded=b"\x89PNG" + b"x" * payload_bytes),
                                initial_pose=pb.Pose(rotation=[1, 0, 0, 0, 1, 0, 0, 0, 1], translation=[0, 0, 0.5]))


def test_request_file_round_trips(tmp_path):
    # sizes chosen to need 1-, 2- and 3-byte varint length prefixes
    requests = RequestSet("RefinePose", [_request(str(i), n) for i, n in enumerate([10, 300, 70000])])
    path = tmp_path / "requests.bin"
    assert write_requests(path, requests) == 3
    back = read_requests(path, "RefinePose")
    assert [m.SerializeToString() for m in back.items] == [m.SerializeToString() for m in requests.items]


def test_track_request_file_groups_streams(tmp_path):
    def stream(object_id, frames):
        start = pb.TrackPoseRequest(start=pb.TrackStart(object_id=object_id))
        return [start, *(pb.TrackPoseRequest(frame=pb.TrackFrame(frame_id=f)) for f in range(frames))]

    path = tmp_path / "track.bin"
    write_requests(path, RequestSet("TrackPose", [stream("1", 3), stream("2", 2)]))
    back = read_requests(path, "TrackPose")
    assert [len(item) for item in back.items] == [4, 3]
    assert [item[0].start.object_id for item in back.items] == ["1", "2"]


def test_with_passes_sets_the_field_on_copies_and_refuses_track_streams():
    requests = RequestSet("RefinePose", [_request(str(i), 10) for i in range(3)])
    three = requests.with_passes(3)
    assert [m.passes for m in three.items] == [3, 3, 3]
    assert [m.passes for m in requests.items] == [0, 0, 0]  # the original is untouched
    with pytest.raises(ValueError, match="TrackPose"):
        RequestSet("TrackPose", [[pb.TrackPoseRequest(start=pb.TrackStart(object_id="1"))]]).with_passes(2)


def test_with_passes_sets_polish_iterations_with_presence():
    """polish_iterations is a proto3 `optional`: 0 (off) must be sent as set, not as unset."""
    requests = RequestSet("RefinePose", [_request(str(i), 10) for i in range(2)])
    assert not any(m.HasField("polish_iterations") for m in requests.items)
    off = requests.with_passes(polish_iterations=0)
    assert all(m.HasField("polish_iterations") and m.polish_iterations == 0 for m in off.items)
    assert [m.passes for m in off.items] == [0, 0]  # passes left as they were
    two = requests.with_passes(2, 1)
    assert [(m.passes, m.polish_iterations) for m in two.items] == [(2, 1), (2, 1)]
    assert requests.with_passes() is requests
    track = RequestSet("TrackPose", [[pb.TrackPoseRequest(start=pb.TrackStart(object_id="1")),
                                      pb.TrackPoseRequest(frame=pb.TrackFrame(frame_id=1))]])
    polished = track.with_passes(polish_iterations=1)
    assert polished.items[0][0].start.polish_iterations == 1 and not track.items[0][0].start.HasField("polish_iterations")
    assert polished.items[0][1].frame.frame_id == 1  # frames unchanged


def test_corrupt_request_files_are_refused(tmp_path):
    path = tmp_path / "requests.bin"
    write_requests(path, RequestSet("RefinePose", [_request("1", 500)]))
    data = path.read_bytes()
    (tmp_path / "truncated.bin").write_bytes(data[:-10])
    with pytest.raises(ValueError, match="claims"):
        read_requests(tmp_path / "truncated.bin", "RefinePose")
    with pytest.raises(ValueError, match="message 0"):
        read_requests(path, "TrackPose")  # a RefinePose file is not a TrackPose one
    (tmp_path / "empty.bin").write_bytes(b"")
    with pytest.raises(ValueError, match="no requests"):
        read_requests(tmp_path / "empty.bin", "RefinePose")


# ----------------------------------------------------------------------------- runner (no server)


class _FakeRpcError(grpc.RpcError):
    def __init__(self, code: grpc.StatusCode, details: str) -> None:
        self._code, self._details = code, details

    def code(self) -> grpc.StatusCode:
        return self._code

    def details(self) -> str:
        return self._details


def test_closed_loop_counts_codes_and_errors():
    def invoke(i: int) -> None:
        if i % 3 == 2:
            raise _FakeRpcError(grpc.StatusCode.RESOURCE_EXHAUSTED, f"server is at capacity (request id {i:016x})")

    report = Report("RefinePose", concurrency=3, connections=1)
    LoadRunner(LoadSpec(concurrency=3, total=12), invoke, report).run()
    d = report.to_dict()
    assert d["count"] == d["sent"] == 12 and d["ok"] == 8
    assert d["status_codes"] == {"OK": 8, "RESOURCE_EXHAUSTED": 4}
    # messages differing only by an id are grouped
    assert d["errors"] == {"RESOURCE_EXHAUSTED: server is at capacity (request id <id>)": 4}
    assert d["mode"] == "closed" and d["shortfall_pct"] is None


def test_open_loop_latency_counts_from_the_intended_send_time():
    """Each call takes >= 100 ms and only one may be in flight, but 50/s are asked: request
    i is due at i * 20 ms yet cannot start before i * 100 ms.  Measured from its due time,
    its latency is >= 100 ms + i * 80 ms; a tester that timed from the actual send would
    report ~100 ms for all of them (coordinated omission)."""
    report = Report("RefinePose", concurrency=1, connections=1, asked_rps=50.0)
    LoadRunner(LoadSpec(concurrency=1, rps=50.0, total=10), lambda i: time.sleep(0.1), report).run()
    assert report.count == 10
    assert report.latencies.max >= 0.1 + 9 * 0.08
    assert report.latencies.percentile(50) >= 0.1 + 4 * 0.08 * (1 - report.latencies.precision)
    assert report.shortfall > 0.5  # about 10/s achieved of 50/s asked
    assert report.to_dict()["max_send_lag_ms"] >= 9 * 80


# ----------------------------------------------------------------------------- against a live server


def _metric(server, name: str, **labels: str) -> float:
    text = urllib.request.urlopen(server.metrics_url, timeout=10).read().decode()
    total = 0.0
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            if s.name == name and all(s.labels.get(k) == v for k, v in labels.items()):
                total += s.value
    return total


def test_cli_closed_loop_report_and_json(server, tmp_path, capsys):
    out, rec = tmp_path / "report.json", tmp_path / "requests.bin"
    rc = cli_main(["loadtest", "--target", server.target, "--total", "12", "--concurrency", "2", "--scenes", "2",
                   "--iterations", "2", "--json", str(out), "--record", str(rec)])
    assert rc == 0
    captured = capsys.readouterr()
    assert re.search(r"done\s+12\b", captured.err), captured.err  # the progress line's final state
    assert "[OK] 12 responses" in captured.out and "Latency histogram" in captured.out
    d = json.loads(out.read_text())
    assert d["count"] == d["sent"] == d["ok"] == 12
    assert d["status_codes"] == {"OK": 12} and d["errors"] == {}
    assert sum(b["count"] for b in d["histogram_ms"]) == 12
    lat = d["latency_ms"]
    chain = [lat["min"], lat["p50"], lat["p90"], lat["p95"], lat["p99"], lat["p99.9"], lat["max"]]
    assert chain == sorted(chain) and lat["min"] > 0
    assert lat["min"] <= lat["mean"] <= lat["max"]
    assert d["rps"] == pytest.approx(12 / d["duration_s"], rel=1e-3)
    assert d["mode"] == "closed" and d["concurrency"] == 2 and d["asked_rps"] is None
    assert len(read_requests(rec, "RefinePose")) == 2


def test_recorded_requests_replay(server, tmp_path):
    rec = tmp_path / "requests.bin"
    generated = generate_requests(DEMO_OBJECTS, "RefinePose", scenes=2, iterations=1, seed=3)
    write_requests(rec, generated)
    iterations_before = _metric(server, "gmflow_iterations_total")
    out = tmp_path / "replay.json"
    rc = cli_main(["loadtest", "--target", server.target, "--requests-file", str(rec), "--total", "4",
                   "--concurrency", "2", "--connections", "2", "--iterations", "3", "--json", str(out), "--no-progress"])
    assert rc == 0
    d = json.loads(out.read_text())
    assert d["status_codes"] == {"OK": 4} and d["connections"] == 2
    # the replayed requests reached the server, with --iterations overriding the recorded 1
    assert _metric(server, "gmflow_iterations_total") - iterations_before == 4 * 3
    replayed = read_requests(rec, "RefinePose")
    assert [m.SerializeToString() for m in replayed.items] == [m.SerializeToString() for m in generated.items]


def test_open_loop_holds_the_asked_rate(server, tmp_path):
    out = tmp_path / "open.json"
    rc = cli_main(["loadtest", "--target", server.target, "--rps", "4", "--duration", "2", "--concurrency", "8",
                   "--scenes", "1", "--iterations", "1", "--json", str(out), "--no-progress"])
    assert rc == 0
    d = json.loads(out.read_text())
    assert d["count"] == 8 and d["status_codes"] == {"OK": 8}  # due at 0, 0.25, ..., 1.75 s
    assert d["mode"] == "open" and d["latency_from"] == "intended send time"
    assert d["send_rate"] == pytest.approx(4.0, rel=0.15)
    assert d["shortfall_pct"] < 15.0


@pytest.mark.parametrize("rpc", ["RefinePoses", "TrackPose"])
def test_batched_and_streaming_rpcs(server, rpc):
    requests = generate_requests(DEMO_OBJECTS, rpc, scenes=1, iterations=1, objects_per_request=2, track_frames=2)
    handled_before = _metric(server, "grpc_server_handled_total", grpc_method=rpc, grpc_code="OK")
    frames_before = _metric(server, "gmflow_stage_seconds_count", stage="encode")
    channels = open_channels(server.target, 1)
    try:
        report = run_load(requests, channels, LoadSpec(concurrency=1, total=2), timeout_s=60)
    finally:
        channels[0].close()
    assert report.status_codes == {"OK": 2}
    assert _metric(server, "grpc_server_handled_total", grpc_method=rpc, grpc_code="OK") - handled_before == 2
    # a TrackPose request is a stream of 2 frames, each one pipeline run; RefinePoses one run
    runs = _metric(server, "gmflow_stage_seconds_count", stage="encode") - frames_before
    assert runs == (4 if rpc == "TrackPose" else 2)


def test_server_errors_are_distributed_by_code(server):
    good = generate_requests(DEMO_OBJECTS, "RefinePose", scenes=1, iterations=1).items[0]
    bad = pb.RefinePoseRequest.FromString(good.SerializeToString())
    bad.object_id = "999"
    channels = open_channels(server.target, 1)
    try:
        report = run_load(RequestSet("RefinePose", [good, bad]), channels, LoadSpec(concurrency=2, total=4))
    finally:
        channels[0].close()
    assert report.status_codes == {"OK": 2, "NOT_FOUND": 2}
    ((message, n),) = report.errors.items()
    assert n == 2 and message.startswith("NOT_FOUND:") and "999" in message
    assert report.ok_latencies.count == 2 and report.latencies.count == 4
