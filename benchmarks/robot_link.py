"""The robot link on loopback: the fake IRC5 (its own process) streaming into the daemon.

Targets (issue 3): a sustained >= 250 Hz pose stream with no message lost and the added
latency from socket to buffer p99 <= 1 ms; the daemon accepts the robot's new session within
100 ms of its call; the clock offset estimate within 1 ms of truth under 2 ms network jitter.
Run: .venv/bin/python benchmarks/robot_link.py
"""

from __future__ import annotations

import asyncio
import gc
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from _common import check, hiccups, machine, summary  # noqa: E402

from cellctl.config import load_settings  # noqa: E402
from cellctl.faults import FaultLog  # noqa: E402
from cellctl.link.codec import FrameDecoder, encode  # noqa: E402
from cellctl.link.protocol import PROTOCOL_VERSION, Direction, Hello, Welcome  # noqa: E402
from cellctl.link.server import RobotLink  # noqa: E402
from cellctl.log import configure_logging  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
FAKE = """
import asyncio, json, sys
from cellctl.link.jobs import load_job
from cellctl.link.motion import plan_job
from devices.fake_irc5 import FakeIRC5, FakeRobotConfig
port, rate, jitter, seconds = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
out = sys.argv[5]
traj = plan_job(load_job("config/jobs/two_layers_straight.yaml"), rate_hz=250)
scale = traj.duration_s / seconds
fake = FakeIRC5(traj, FakeRobotConfig(port=port, rate_hz=rate, jitter_s=jitter, time_scale=scale,
                                      linger_s=0.05), keep_stamps=True)
rep = asyncio.run(fake.run())
json.dump({"poses": rep.poses, "stamps": rep.stamps, "truth": rep.truth}, open(out, "w"))
"""


async def stream(rate_hz: float, jitter_s: float, seconds: float) -> dict:
    trace: dict[int, tuple[float, float, float]] = {}
    link = RobotLink(load_settings(None, ["robot.listen_port=0"]).robot, FaultLog(),
                     trace=lambda seq, t_read, t_done, cpu: trace.__setitem__(seq, (t_read, t_done, cpu)))
    steal0 = _steal_ticks()
    await link.start()
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
        out = f.name
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-c", FAKE, str(link.port), str(rate_hz), str(jitter_s), str(seconds), out,
        cwd=str(ROOT))
    await proc.wait()
    await asyncio.sleep(0.1)
    sent = json.loads(Path(out).read_text())
    Path(out).unlink()
    await link.close()
    stamps = np.array(sent["stamps"])  # seq, robot t, pc sent
    seqs = stamps[:, 0].astype(int)
    got = np.array([trace.get(int(s), (np.nan, np.nan, np.nan)) for s in seqs])
    truth = np.array(sent["truth"])  # robot t, pc stamped
    clock = link.clock
    settled = truth[:, 1] > truth[0, 1] + 5.0
    err = np.abs(np.array([clock.to_pc(r) for r in truth[settled, 0]]) - truth[settled, 1])
    m = link.metrics
    span = float(stamps[-1, 2] - stamps[0, 2])
    return {"sent": int(sent["poses"]), "received": m.poses, "lost": m.lost_frames,
            "gaps": m.seq_gaps, "duplicates": m.duplicates, "rate_hz": len(stamps) / span,
            "added_ms": (got[:, 1] - got[:, 0]) * 1000.0, "cpu_ms": got[:, 2] * 1000.0,
            "steal_pct": 100.0 * (_steal_ticks() - steal0) / (100.0 * span * 2),
            "end_to_end_ms": (got[:, 1] - stamps[:, 2]) * 1000.0,
            "clock_err_ms": err * 1000.0, "clock_unc_ms": clock.uncertainty_s * 1000.0}


def _steal_ticks() -> int:
    """Ticks the hypervisor took from this VM's CPUs (USER_HZ, all CPUs): the noise floor."""
    try:
        with open("/proc/stat") as f:
            return int(f.readline().split()[8])
    except (OSError, IndexError, ValueError):
        return 0


async def reconnects(n: int = 100) -> np.ndarray:
    """Calls from the robot's address while its previous session is still open (a robot that
    restarted without closing): the new session must be welcomed at once."""
    link = RobotLink(load_settings(None, ["robot.listen_port=0"]).robot, FaultLog(repeat_s=60.0))
    await link.start()
    hello = encode(Hello(PROTOCOL_VERSION, 0, "bench", "6.13", "T_ROB1"), 0)
    writers, out = [], []
    for _ in range(n):
        t0 = time.monotonic()
        reader, writer = await asyncio.open_connection("127.0.0.1", link.port)
        writer.write(hello)
        decoder = FrameDecoder(accept=Direction.DAEMON_TO_ROBOT)
        frames = []
        while not frames:
            frames = decoder.feed(await reader.read(64))
        assert isinstance(frames[0].message, Welcome)
        out.append((time.monotonic() - t0) * 1000.0)
        writers.append(writer)
    for w in writers:
        w.close()
    await link.close()
    return np.array(out)


def _stream_runs(rate: float, seconds: float, runs: int) -> None:
    """Several runs, as one run's p99 on a shared VM swings with the machine's own hiccups:
    the check is on the median run, and the pooled figure and every run are printed."""
    p99s, pooled, ok = [], [], True
    for k in range(runs):
        r = asyncio.run(stream(rate, 0.0, seconds))
        added = r["added_ms"]
        p99s.append(float(np.nanpercentile(added, 99)))
        pooled.append(added)
        ok &= r["received"] == r["sent"] and r["lost"] == 0 and r["rate_hz"] >= 0.97 * rate
        print(f"  {rate:.0f} Hz run {k + 1}, {seconds:.0f} s: sent {r['sent']}, received "
              f"{r['received']}, lost {r['lost']}, duplicates {r['duplicates']}, rate "
              f"{r['rate_hz']:.1f} Hz; socket->buffer p50 {np.nanpercentile(added, 50):.3f} ms, "
              f"p99 {p99s[-1]:.3f} ms, max {np.nanmax(added):.2f} ms (CPU time in it: p99 "
              f"{np.nanpercentile(r['cpu_ms'], 99):.3f} ms); sender->buffer p99 "
              f"{np.nanpercentile(r['end_to_end_ms'], 99):.3f} ms; steal {r['steal_pct']:.1f} %")
    allp = np.concatenate(pooled)
    print(f"  {rate:.0f} Hz over {runs} runs: p99 per run {', '.join(f'{p:.3f}' for p in p99s)} ms; "
          f"pooled p50 {np.nanpercentile(allp, 50):.3f} ms, p99 {np.nanpercentile(allp, 99):.3f} ms, "
          f"p99.9 {np.nanpercentile(allp, 99.9):.3f} ms")
    check(f"{rate:.0f} Hz sustained, none lost", ok, f"every run of {runs}")
    med = float(np.median(p99s))
    check(f"{rate:.0f} Hz: socket to buffer p99 <= 1 ms", med <= 1.0,
          f"median run p99 {med:.3f} ms (runs {min(p99s):.3f}-{max(p99s):.3f} ms)")


def main(runs: int = 3) -> int:
    configure_logging("json", "error")
    gc.collect()
    gc.freeze()  # as the daemon does once started: the collector skips what start-up allocated
    print(f"== robot link on loopback, {machine()}")
    rate, longest, lost = hiccups()
    print(f"  machine noise floor: a clock-reading loop is held up > 1 ms {rate:.1f} times/s "
          f"(longest {longest:.1f} ms, {lost * 100:.1f} % of the time lost); every such hiccup "
          "that lands between a read and its store shows in the tail below")
    _stream_runs(250.0, 10.0, runs)
    _stream_runs(500.0, 6.0, runs)
    r = asyncio.run(stream(250.0, 0.002, 30.0))
    err = r["clock_err_ms"]
    print(f"  250 Hz with 2 ms jitter, 30 s: clock offset error after 5 s: RMS "
          f"{np.sqrt(np.mean(err ** 2)):.3f} ms, max {err.max():.3f} ms (stated 1-sigma "
          f"{r['clock_unc_ms']:.3f} ms); {r['received']}/{r['sent']} received")
    check("clock offset within 1 ms of truth under 2 ms jitter", err.max() <= 1.0,
          f"max {err.max():.3f} ms over {err.size} poses")
    t = asyncio.run(reconnects())
    print(f"  reconnect (call to WELCOME), 100 calls: median {np.median(t):.2f} ms, max {t.max():.2f} ms")
    check("new session accepted within 100 ms of the call", t.max() <= 100.0, f"max {t.max():.2f} ms")
    return summary()


if __name__ == "__main__":
    raise SystemExit(main())
