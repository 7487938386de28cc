"""Scale-out figure: `gmflow loadtest` through Envoy with 1 vs 2 replicas on loopback.

    .venv/bin/python -m scripts.scaleout [DURATION_S]

Starts two servers (2 workers, 1 ORT thread each) and Envoy with deploy/envoy.yaml rendered
for STATIC endpoints (the test suite's process helpers), then alternates 1, 2, 1, 2 replicas
under a closed loop of 8 concurrent RefinePose calls (N = 4) and prints RPS, latency and
each replica's CPU seconds."""

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from grpc_health.v1 import health_pb2

from tests.support import ServerProcess, model_dir
from tests.test_envoy import EnvoyProcess, render_envoy

CONC, ITERS = "8", "4"


def cpu_s(pid):
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / 100.0


def run(replicas, tmp, tag, duration):
    cfg = Path(tmp) / f"envoy-{tag}.yaml"
    r = render_envoy("--discovery=STATIC", *[f"--upstream={s.target}" for s in replicas],
                     *[f"--health-port={s.health_port}" for s in replicas], "--listen=127.0.0.1:0",
                     "--admin=127.0.0.1:0", "--health-check-interval=0.5s", output=cfg)
    assert r.returncode == 0, r.stderr
    (Path(tmp) / tag).mkdir()
    envoy = EnvoyProcess(cfg, Path(tmp) / tag)
    try:
        envoy.start()
    except Exception:
        print("ENVOY LOG", envoy.log(), envoy.proc.poll(), envoy.cmd)
        raise
    try:
        while envoy.healthy_hosts() < len(replicas):
            time.sleep(0.1)
        target = f"127.0.0.1:{envoy.listener_port()}"
        out = Path(tmp) / f"{tag}.json"
        cpu0 = [cpu_s(s.proc.pid) for s in replicas]
        subprocess.run([sys.executable, "-m", "service.cli", "loadtest", "--target", target, "-c", CONC, "-z", duration,
                        "--iterations", ITERS, "--warmup", "4", "--no-progress", "--json", str(out)], check=True,
                       stdout=subprocess.DEVNULL)
        cpu = [cpu_s(s.proc.pid) - c for s, c in zip(replicas, cpu0)]
        rep = json.loads(out.read_text())
        return rep, cpu
    finally:
        envoy.stop()


def main() -> None:
    duration = sys.argv[1] if len(sys.argv) > 1 else "15"
    with tempfile.TemporaryDirectory() as tmp:
        servers = [ServerProcess(model=model_dir(), workers=2, ort_threads=1) for _ in range(2)]
        try:
            for s in servers:
                s.start(wait_serving=False, timeout_s=300)
            for s in servers:
                s.wait_health(health_pb2.HealthCheckResponse.SERVING, 300)
            print("rss after warm-up MiB", [round(s.rss_bytes() / 2**20) for s in servers])
            for k, n in enumerate([1, 2, 1, 2]):
                rep, cpu = run(servers[:n], tmp, f"r{n}-{k}", duration)
                keys = {k2: rep.get(k2) for k2 in ("count", "duration_s", "rps", "codes", "status_codes")}
                lat = rep.get("latency_ms") or rep.get("latency") or {}
                print(f"replicas={n}", json.dumps(keys), "latency", json.dumps(lat)[:300],
                      "server cpu s", [round(c, 1) for c in cpu], flush=True)
            print("rss after load MiB", [round(s.rss_bytes() / 2**20) for s in servers])
        finally:
            for s in servers:
                s.stop()


if __name__ == "__main__":
    main()
