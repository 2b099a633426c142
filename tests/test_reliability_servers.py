"""Issue 16, servers and signals: the CLIs that start servers (``inspect --rerun-serve/--rerun-spawn/--rerun-connect``,
``serve``) as subprocesses, with busy ports, foreign listeners, hosts that are not local, IPv6, and SIGINT / SIGTERM /
SIGKILL; afterwards no process of theirs, no port they printed and no partial file may be left.

Waits are generous deadlines (minutes) polled, never fixed sleeps: a loaded 2-core machine is slow. Every process a
test starts is killed in a ``finally`` (with its whole tree).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import psutil
import pytest
import torch
from conftest import ipv6_loopback, tiny_config

REPO = Path(__file__).resolve().parents[1]
KITTI_SIM = REPO / "assets" / "kitti_sim"
FRAME = KITTI_SIM / "training" / "velodyne" / "000000.bin"
DEADLINE_S = 300.0  # for anything that should happen: start-up, a ready line, shutdown
FAIL_FAST_S = 120.0  # for bad input that should be refused at once (before the model loads)


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The conftest tiny POP-RCNN-V (every stage), untrained, as a checkpoint: quick to load and to run."""
    from detector.checkpoint import save_checkpoint
    from detector.model import PopRcnn

    torch.manual_seed(0)
    return save_checkpoint(
        PopRcnn(tiny_config(score_thresh=0.0)).eval(), tmp_path_factory.mktemp("c") / "t.safetensors"
    )


class Run:
    """A CLI run as a subprocess: stdout and stderr collected by threads (a silent child cannot block the test), the
    process tree remembered, everything killed by :meth:`close`."""

    def __init__(self, module: str, *args: str | Path, cwd: Path = REPO) -> None:
        # line by line through the pipe; and the code of this checkout, whatever the cwd (not an installed copy)
        path = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": path}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", module, *map(str, args)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=cwd,
            env=env,
        )
        self.out: list[str] = []
        self.err: list[str] = []
        self.tree: set[int] = set()
        self._readers = [
            threading.Thread(target=self._read, args=(self.proc.stdout, self.out), daemon=True),
            threading.Thread(target=self._read, args=(self.proc.stderr, self.err), daemon=True),
        ]
        for t in self._readers:
            t.start()

    @staticmethod
    def _read(stream, into: list[str]) -> None:
        for line in stream:
            into.append(line.rstrip("\n"))

    def wait_line(self, pattern: str, deadline_s: float = DEADLINE_S, *, fail_on: str | None = None) -> re.Match:
        """The first stdout line matching ``pattern``; fails when the process exits first or ``fail_on`` shows up."""
        end = time.monotonic() + deadline_s
        while time.monotonic() < end:
            for line in list(self.out):
                if m := re.search(pattern, line):
                    self.remember_tree()
                    return m
            if fail_on is not None and any(re.search(fail_on, ln) for ln in self.out + self.err):
                pytest.fail(f"{fail_on!r} appeared: {self.out + self.err}")
            if self.proc.poll() is not None:
                self._join()
                if any(re.search(pattern, ln) for ln in self.out):
                    continue
                pytest.fail(f"exited ({self.proc.returncode}) before {pattern!r}: {self.out} {self.err}")
            time.sleep(0.1)
        pytest.fail(f"no line {pattern!r} after {deadline_s} s: {self.out} {self.err}")

    def remember_tree(self) -> set[int]:
        with contextlib.suppress(psutil.Error):
            self.tree |= {c.pid for c in psutil.Process(self.proc.pid).children(recursive=True)}
        return self.tree

    def wait(self, deadline_s: float = DEADLINE_S, *, fail_on: str | None = None) -> int:
        """The exit status, polling (so a line like ``serving ...`` from a run that should have failed ends the
        test at once)."""
        end = time.monotonic() + deadline_s
        while self.proc.poll() is None:
            self.remember_tree()
            if fail_on is not None and any(re.search(fail_on, ln) for ln in self.out + self.err):
                pytest.fail(f"{fail_on!r} appeared: {self.out + self.err}")
            if time.monotonic() > end:
                pytest.fail(f"still running after {deadline_s} s: {self.out} {self.err}")
            time.sleep(0.1)
        self._join()
        return self.proc.returncode

    def _join(self) -> None:
        for t in self._readers:
            t.join(timeout=DEADLINE_S)

    def error_lines(self) -> list[str]:
        return [ln for ln in self.err if ln.strip()]

    def close(self) -> None:
        self.remember_tree()
        procs = []
        for pid in {self.proc.pid, *self.tree}:
            with contextlib.suppress(psutil.Error):
                procs.append(psutil.Process(pid))
        for p in procs:
            with contextlib.suppress(psutil.Error):
                p.kill()
        psutil.wait_procs(procs, timeout=DEADLINE_S)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=DEADLINE_S)


@contextlib.contextmanager
def run(module: str, *args: str | Path, cwd: Path = REPO) -> Iterator[Run]:
    r = Run(module, *args, cwd=cwd)
    try:
        yield r
    finally:
        r.close()


@contextlib.contextmanager
def held_port(host: str = "127.0.0.1") -> Iterator[int]:
    """A port that another program (this test) listens on, and never answers."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.bind((host, 0))
        s.listen()
        yield s.getsockname()[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def listening(ports: set[int]) -> set[int]:
    return {c.laddr.port for c in psutil.net_connections("tcp") if c.status == psutil.CONN_LISTEN} & ports


def alive(pids: set[int]) -> set[int]:
    out = set()
    for pid in pids:
        with contextlib.suppress(psutil.NoSuchProcess):
            if psutil.Process(pid).status() != psutil.STATUS_ZOMBIE:
                out.add(pid)
    return out


def wait_gone(pids: set[int], ports: set[int], deadline_s: float = DEADLINE_S) -> tuple[set[int], set[int]]:
    """Poll until the processes are gone and nothing listens on the ports; what is left otherwise."""
    end = time.monotonic() + deadline_s
    while (alive(pids) or listening(ports)) and time.monotonic() < end:
        time.sleep(0.2)
    return alive(pids), listening(ports)


def rerun_processes_on(port: int) -> list[str]:
    """Command lines of Rerun processes that were given ``port``."""
    found = []
    for p in psutil.process_iter(["cmdline"]):
        cmd = p.info.get("cmdline") or []
        if any("rerun" in c for c in cmd[:3]) and str(port) in cmd:
            found.append(" ".join(cmd))
    return found


SERVING = r"serving the web viewer at (http://127\.0\.0\.1:(\d+)/\?url=rerun\+http://127\.0\.0\.1:(\d+)/proxy)"

# ------------------------------------------------------------------------------------------------ inspect (Rerun)


@pytest.mark.parametrize(
    ("mode", "flag"), [("--rerun-serve", "--port"), ("--rerun-serve", "--web-port"), ("--rerun-spawn", "--port")]
)
def test_busy_rerun_port_is_refused(tiny_ckpt: Path, mode: str, flag: str) -> None:
    """A port someone else listens on: one line, exit 2, before any work; never streaming into that program."""
    with held_port() as busy, run("workbench.inspect", FRAME, "--checkpoint", tiny_ckpt, mode, flag, busy) as r:
        assert r.wait(FAIL_FAST_S, fail_on=r"serving the web viewer|detections") == 2
        err = r.error_lines()
        assert len(err) == 1 and f"{flag} {busy}" in err[0] and "in use" in err[0], err
        assert not rerun_processes_on(busy)


def test_rerun_connect_to_a_dead_or_foreign_endpoint(tiny_ckpt: Path) -> None:
    """Nobody listening, or a listener that is not Rerun (accepts, never answers): one line, exit 2, no hang."""
    dead = free_port()
    with held_port() as foreign:
        for port, msg in ((dead, "nothing listens there"), (foreign, "does not answer like a Rerun viewer")):
            url = f"rerun+http://127.0.0.1:{port}/proxy"
            with run("workbench.inspect", FRAME, "--checkpoint", tiny_ckpt, "--rerun-connect", url) as r:
                assert r.wait(FAIL_FAST_S, fail_on="detections") == 2, r.err
                err = r.error_lines()
                assert len(err) == 1 and url in err[0] and msg in err[0], err


def test_rerun_connect_streams_to_a_running_rerun_server(tiny_ckpt: Path) -> None:
    """The checks of ``--rerun-connect`` accept a real Rerun gRPC server (here ``rerun --serve-grpc`` on loopback)."""
    import rerun_cli

    port = free_port()
    binary = Path(rerun_cli.__file__).parent / "rerun"
    cmd = [str(binary), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)]
    server = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, "RERUN_ANALYTICS": "0"}
    )
    try:
        end = time.monotonic() + DEADLINE_S
        while port not in listening({port}) and server.poll() is None and time.monotonic() < end:
            time.sleep(0.1)
        assert server.poll() is None and listening({port}), "rerun --serve-grpc did not start"
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        with run("workbench.inspect", FRAME, "--checkpoint", tiny_ckpt, "--rerun-connect", url) as r:
            assert r.wait() == 0, r.err
            assert f"streamed 1 frame(s) to {url}" in r.out, r.out
    finally:
        server.kill()
        server.wait(timeout=DEADLINE_S)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_rerun_serve_stops_on_a_signal_and_leaves_nothing(tiny_ckpt: Path, sig: signal.Signals) -> None:
    """Ctrl-C or SIGTERM (kill PID) while serving: exit 0, and the server's whole process tree (the real viewer
    binary, not only a shim) and both ports are gone."""
    with run("workbench.inspect", FRAME, "--checkpoint", tiny_ckpt, "--rerun-serve") as r:
        m = r.wait_line(SERVING)
        web_port, grpc_port = int(m.group(2)), int(m.group(3))
        assert r.tree, "the server runs as a child process"
        held = {c.laddr.port for pid in r.tree for c in psutil.Process(pid).net_connections("tcp")
                if c.status == psutil.CONN_LISTEN}  # fmt: skip
        assert held == {web_port, grpc_port}  # our own server holds both printed ports
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=60) as page:
            assert page.status == 200 and b"rerun" in page.read(65536).lower()
        r.proc.send_signal(sig)
        assert r.wait() == 0, r.err
        assert "stopping the viewer server" in r.err
        assert wait_gone(r.tree, {web_port, grpc_port}) == (set(), set())


def test_rerun_serve_killed_takes_its_server_along(tiny_ckpt: Path) -> None:
    """Even SIGKILL, where no handler runs: the server learns that its parent died and exits."""
    with run("workbench.inspect", FRAME, "--checkpoint", tiny_ckpt, "--rerun-serve") as r:
        m = r.wait_line(SERVING)
        ports = {int(m.group(2)), int(m.group(3))}
        r.proc.kill()
        r.wait()
        assert wait_gone(r.tree, ports) == (set(), set())


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_rerun_save_interrupted_leaves_no_file(tmp_path: Path, sig: signal.Signals) -> None:
    """A long ``--rerun-save`` run (20 frames, the demo model) signalled after its first frame: one line, exit status
    128 + signal (130 for both is accepted), and neither the recording nor a ``.partial`` file is left."""
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    frames = tmp_path / "frames"  # a folder of 20 frames (a repeated --ids is refused)
    frames.mkdir()
    for i in range(20):
        shutil.copy(KITTI_SIM / "training" / "velodyne" / f"00000{i % 2}.bin", frames / f"{i:06d}.bin")
    args = (frames, "--rerun-save", out_dir / "rec.rrd")
    with run("workbench.inspect", *args) as r:
        r.wait_line(r"^0000\d\d: [\d,]+ points")
        r.proc.send_signal(sig)
        rc = r.wait()
        assert rc in {128 + sig, 130}, (rc, r.err)
        assert any("interrupted" in ln for ln in r.err) and not any("Traceback" in ln for ln in r.err), r.err
    assert list(out_dir.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["frames", "out"]


# ------------------------------------------------------------------------------------------------ serve (viser)

SERVE_READY = r"serving the workbench at (http://(\S+):(\d+))"


def test_serve_refuses_a_busy_port(tiny_ckpt: Path) -> None:
    """viser alone would serve on the next port, silently."""
    with held_port() as busy, run("workbench.serve", FRAME, "--checkpoint", tiny_ckpt, "--port", busy) as r:
        assert r.wait(FAIL_FAST_S, fail_on="serving the workbench") == 2
        err = r.error_lines()
        assert len(err) == 1 and f"--port {busy}" in err[0] and "in use" in err[0], err
        assert not listening({busy + 1})


def test_serve_host_that_is_not_local_fails_fast(tiny_ckpt: Path) -> None:
    """192.0.2.1 (TEST-NET) is no address of this machine: binding fails at once (only bound, never connected to)."""
    with run("workbench.serve", FRAME, "--checkpoint", tiny_ckpt, "--host", "192.0.2.1", "--port", "45000") as r:
        assert r.wait(FAIL_FAST_S, fail_on="serving the workbench") == 2
        err = r.error_lines()
        assert len(err) == 1 and "--host 192.0.2.1: not an address of this machine" in err[0], err


def test_serve_on_all_interfaces_warns_and_says_where_it_is_bound(tiny_ckpt: Path) -> None:
    with run("workbench.serve", FRAME, "--checkpoint", tiny_ckpt, "--host", "0.0.0.0", "--max-points", "500") as r:
        m = r.wait_line(SERVE_READY)
        url, port = m.group(1), int(m.group(3))
        assert url == f"http://127.0.0.1:{port}"  # opened locally through loopback ...
        assert f"bound to 0.0.0.0:{port}" in r.out[-1]  # ... and the real bound address is said
        assert any(ln.startswith("WARNING") and "reachable from other machines" in ln for ln in r.err), r.err
        with urllib.request.urlopen(url, timeout=60) as page:
            assert page.status == 200
        r.proc.send_signal(signal.SIGTERM)
        assert r.wait() == 0, r.err
        assert wait_gone({r.proc.pid}, {port}) == (set(), set())


@pytest.mark.skipif(not ipv6_loopback(), reason="no IPv6 loopback on this machine")
def test_serve_on_ipv6_loopback(tiny_ckpt: Path) -> None:
    with run("workbench.serve", FRAME, "--checkpoint", tiny_ckpt, "--host", "::1", "--max-points", "500") as r:
        m = r.wait_line(SERVE_READY)
        url, port = m.group(1), int(m.group(3))
        assert url == f"http://[::1]:{port}"
        assert not any(ln.startswith("WARNING") for ln in r.err), r.err  # loopback: nothing to warn about
        with urllib.request.urlopen(url, timeout=60) as page:
            assert page.status == 200
        r.proc.send_signal(signal.SIGINT)
        assert r.wait() == 0, r.err
        assert wait_gone({r.proc.pid}, {port}) == (set(), set())


# ------------------------------------------------------------------------------------------------ workbench.process


def test_readiness_needs_our_own_process_on_the_port() -> None:
    """Something accepting TCP on the port is not enough: the child's own tree must listen there."""
    from detector.cli import UsageError
    from workbench.process import ChildServer

    sleeper = [sys.executable, "-c", "import time; time.sleep(600)"]
    with held_port() as busy:
        srv = ChildServer(sleeper, name="sleeper", host="127.0.0.1", ports={"--port": busy})
        with srv, pytest.raises(UsageError, match=f"sleeper is not listening on --port {busy}"):
            srv.wait_ready(timeout=3)
        assert wait_gone({srv.pid}, set()) == (set(), set())
    failing = [sys.executable, "-c", "import sys; print('Error: no such thing', file=sys.stderr); sys.exit(3)"]
    with ChildServer(failing, name="failing", host="127.0.0.1", ports={"--port": free_port()}) as srv:
        with pytest.raises(UsageError, match=r"failing exited before it was ready \(exit status 3: Error: no such"):
            srv.wait_ready(timeout=DEADLINE_S)


def test_stop_ends_the_whole_tree_of_a_shim() -> None:
    """Like the ``rerun`` console script: a Python parent that runs the real server as its child."""
    from workbench.process import ChildServer, http_get

    port = free_port()
    server = [sys.executable, "-m", "http.server", "--bind", "127.0.0.1", str(port)]
    shim = [sys.executable, "-c", f"import subprocess; subprocess.call({server!r})"]
    for error in (None, RuntimeError("an error inside the set-up")):
        srv = ChildServer(shim, name="shim", host="127.0.0.1", ports={"--port": port})
        with contextlib.suppress(RuntimeError), srv:
            srv.wait_ready(timeout=DEADLINE_S, probe=lambda: (http_get("127.0.0.1", port) or (0,))[0] == 200)
            tree = srv.pids()
            assert len(tree) == 2
            if error is not None:
                raise error
        assert wait_gone(tree, {port}) == (set(), set()), error


def test_signals_raise_and_clean_up_is_shielded() -> None:
    from workbench.process import Terminated, shielded, signal_exits

    with signal_exits():
        with pytest.raises(Terminated) as e:
            os.kill(os.getpid(), signal.SIGTERM)
            end = time.monotonic() + DEADLINE_S
            while time.monotonic() < end:  # the handler raises long before
                time.sleep(0.05)
        assert e.value.signum == signal.SIGTERM
        finished = False
        with pytest.raises(KeyboardInterrupt):
            with shielded():
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.5)  # the signal arrives meanwhile and is held back
                finished = True
        assert finished  # the clean-up ran to its end, then the interrupt came


def test_addresses() -> None:
    from detector.cli import UsageError
    from workbench.process import check_bindable, exposure_warning, parse_host, url_host

    assert parse_host("[::1]") == "::1" and url_host("::1") == "[::1]" and url_host("0.0.0.0") == "127.0.0.1"
    assert url_host("::") == "[::1]" and exposure_warning("127.0.0.1") is None and exposure_warning("::1") is None
    assert "reachable from other machines" in (exposure_warning("0.0.0.0") or "")
    with pytest.raises(UsageError, match="must be an IP address"):
        parse_host("example.com")
    with pytest.raises(UsageError, match="not an address of this machine"):
        check_bindable("192.0.2.1", 45000)
    with held_port() as busy, pytest.raises(UsageError, match=f"--port {busy}: the port is already in use"):
        check_bindable("127.0.0.1", busy)
