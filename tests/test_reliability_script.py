"""tests/reliability/ without running it (the run itself is ``make reliability``): the plan each
--scale gives, argument handling, the report writer, the orchestration with stand-in stages, and
the large textured BOP objects the soak serves."""

from __future__ import annotations

import json

import pytest

from service.catalog import ObjectCatalog
from tests.reliability import report, run, stages
from tests.reliability.meshes import LargeObject, write_soak_objects
from tests.support import DEMO_OBJECTS, REPO_ROOT


def test_scale_one_is_the_production_figures():
    plan = run.plan_for(1.0)
    assert plan.fuzz_calls == 10_000 and plan.soak_calls == 20_000 and plan.soak_warmup_calls == 200
    assert plan.overload_s == 60.0 and plan.overload_callers == 40  # 4 x (2 workers + queue 8)
    assert plan.sigterm_rounds >= 1 and plan.envoy_replicas == 3 and plan.envoy_calls >= 1000


def test_small_scales_shrink_counts_down_to_floors():
    plan = run.plan_for(0.02)
    assert plan.fuzz_calls == 200 and plan.soak_calls == 400 and plan.overload_s == 5.0
    assert plan.overload_callers == 40 and plan.sigterm_rounds == 1 and plan.envoy_calls == 100
    tiny = run.plan_for(1e-6)
    assert tiny.fuzz_calls == 40 and tiny.soak_calls == 400 and tiny.soak_calls > tiny.soak_warmup_calls


def test_fuzz_calls_split_like_the_test_suites_mix():
    counts = stages.fuzz_counts(10_000)
    assert abs(sum(counts.values()) - 10_000) <= 2
    assert counts["RefinePose"] == 5000 and counts["wire"] == 2667
    assert all(n >= 1 for n in stages.fuzz_counts(1).values())


def test_arguments_are_checked():
    parser = run.build_parser()
    args = parser.parse_args(["--scale", "0.02", "--stages", "fuzz,soak"])
    assert args.scale == 0.02 and args.stages == ["fuzz", "soak"] and args.report is None
    assert parser.parse_args([]).stages == list(run.STAGES)
    for bad in (["--scale", "0"], ["--scale", "-1"], ["--stages", "fuzz,nope"], ["--stages", ","]):
        with pytest.raises(SystemExit):
            parser.parse_args(bad)


def test_only_the_full_run_writes_the_committed_report():
    assert run.default_report(1.0) == REPO_ROOT / "docs" / "results" / "reliability" / "long_run.md"
    scratch = run.default_report(0.02)
    assert scratch == REPO_ROOT / "runs" / "reliability" / "scale-0.02.md"
    assert "runs/" in (REPO_ROOT / ".gitignore").read_text().split()  # never committed by accident


def test_stage_result_passes_only_with_checks_all_passing():
    result = stages.StageResult("x")
    assert not result.passed  # no check, no pass
    result.check("a", 1, "< 2", True)
    assert result.passed
    result.check("b", 3, "< 2", False)
    assert not result.passed and result.as_dict()["checks"][1] == {"what": "b", "value": 3, "bound": "< 2",
                                                                   "passed": False}


def fake_stage(name: str, passed: bool = True) -> stages.StageResult:
    result = stages.StageResult(name, figures={"calls": 12, "codes": {"OK": 12}})
    result.check("calls lost", 0 if passed else 2, "0", passed)
    return result


def test_report_lists_every_check_and_figure(tmp_path):
    record = {"date": "2026-01-01 00:00 UTC", "commit": "abc", "command": "make reliability",
              "machine": {"cpu": "cpu", "cores": 2, "memory_gib": 8.0, "os": "Debian", "kernel": "6", "python": "3"}}
    results = [fake_stage("fuzz").as_dict(), fake_stage("soak", passed=False).as_dict(),
               {"name": "envoy_kill", "passed": False, "seconds": 1.0, "figures": {}, "checks": [],
                "error": "RuntimeError('no envoy')"}]
    json_path = report.write(tmp_path / "r.md", record, {"scale": 0.5}, results, 125.0,
                             {"start": "1.00", "end": "2.00"})
    text = (tmp_path / "r.md").read_text()
    assert text.startswith(f"# {report.TITLE}") and "`make reliability`" in text and "- **Scale:** 0.5" in text
    assert "| fuzz | calls lost | 0 | 0 | pass |" in text and "| soak | calls lost | 2 | 0 | **FAIL** |" in text
    assert "| envoy_kill | ran | RuntimeError('no envoy') | no error | **FAIL** |" in text
    assert "- **codes:** {\"OK\": 12}" in text and "1 of 3 passed" in text and "2.1 min" in text
    data = json.loads(json_path.read_text())
    assert data["passed"] is False and [s["name"] for s in data["stages"]] == ["fuzz", "soak", "envoy_kill"]


def test_main_runs_the_chosen_stages_and_reports_a_failing_one(tmp_path, monkeypatch):
    monkeypatch.setattr(stages, "fuzz_stage", lambda calls: fake_stage("fuzz"))
    monkeypatch.setattr(stages, "overload_stage", lambda seconds, callers: fake_stage("overload"))

    def broken(*args):
        raise RuntimeError("server did not start")

    monkeypatch.setattr(stages, "soak_stage", broken)
    out = tmp_path / "report.md"
    assert run.main(["--scale", "0.02", "--stages", "fuzz,overload", "--report", str(out)]) == 0
    data = json.loads(out.with_suffix(".json").read_text())
    assert data["plan"]["fuzz_calls"] == 200 and data["run"]["command"].startswith("python -m tests.reliability.run")
    assert run.main(["--scale", "0.02", "--stages", "fuzz,soak", "--report", str(out)]) == 1
    soak = json.loads(out.with_suffix(".json").read_text())["stages"][1]
    assert soak["name"] == "soak" and not soak["passed"] and "server did not start" in soak["error"]


def test_soak_objects_are_demo_copies_plus_textured_bop_meshes(tmp_path):
    small = (LargeObject(101, 2, (64, 32), (30.0, 20.0, 10.0)),)
    folder = tmp_path / "objects"
    ids = write_soak_objects(folder, DEMO_OBJECTS, large=small)
    demo_ids = json.loads((DEMO_OBJECTS / "models_info.json").read_text())
    assert ids == sorted([*demo_ids, "101"], key=int)
    assert not any(p.is_symlink() for p in folder.iterdir())  # the catalog refuses links out of its folder
    header = (folder / "obj_000101.ply").read_bytes().split(b"end_header")[0].decode()
    assert "comment TextureFile obj_000101.png" in header and "property float texture_u" in header
    obj = ObjectCatalog(folder).get("101")
    assert obj.face_count == 320 and obj.mesh.visual.kind == "texture"
    assert obj.mesh.visual.material.image.size == (64, 32)
    np_extents = obj.mesh.extents * 1000  # mm: a lumpy ellipsoid of the given radii
    assert 50 < np_extents[0] < 70 and 10 < np_extents[2] < 30
    assert obj.info.diameter == pytest.approx(json.loads((folder / "models_info.json").read_text())["101"]["diameter"]
                                              / 1000)


def test_the_large_objects_meet_the_soaks_bounds():
    """Tens of thousands of faces and a 1k-2k texture each (20 480 faces at 5 subdivisions)."""
    for spec in stages.LARGE_OBJECTS:
        faces = 20 * 4 ** spec.subdivisions
        assert 10_000 <= faces < 100_000 and all(1024 <= side <= 2048 for side in spec.texture_size)


def test_drain_is_read_from_the_servers_log():
    log = "\n".join(["2026-12-18 10:09:10,001 INFO service.server [-] ready: model m",
                     "2026-12-18 10:09:16,103 INFO service.server [-] signal SIGTERM: draining (grace 10.0 s)",
                     "2026-12-18 10:09:16,900 INFO service.x [-] keepalive stopped soon",
                     "2026-12-18 10:09:17,633 INFO service.server [-] stopped"])
    assert stages.drain_seconds(log) == 1.53
    assert stages.drain_seconds("2026-12-18 10:09:17,633 INFO service.server [-] stopped") is None


def test_long_curves_are_thinned_for_the_text_keeping_both_ends():
    curve = {i: float(i) for i in range(1, 102)}
    kept = stages.thinned(curve, 11)
    assert len(kept) == 11 and min(kept) == 1 and max(kept) == 101
    assert stages.thinned({1: 1.0, 2: 2.0}, 11) == {1: 1.0, 2: 2.0}
