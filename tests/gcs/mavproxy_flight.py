"""A ground station flight with MAVProxy (ArduPilot's command-line ground station), typed at
its prompt as an operator would.

Run by tests/gcs.rs against the ArduPilot-flavour mock vehicle: MAVProxy connects and downloads
the parameters; the script sets GUID_TIMEOUT to 1.5 s, switches to GUIDED, arms, takes off to
1 m, sends one velocity command (0.5 m/s north) — which ArduCopter follows until GUID_TIMEOUT and
then stops — switches to LAND and waits for the disarm. Every step waits for MAVProxy's own
output, with a deadline; each prints one JSON line the Rust test reads.

    python mavproxy_flight.py udpout:127.0.0.1:PORT WORKDIR
"""

import json
import os
import queue
import re
import subprocess
import sys
import threading
import time


def say(step, **kw):
    print(json.dumps({"step": step, **kw}), flush=True)


class Mavproxy:
    def __init__(self, master, workdir):
        exe = os.path.join(os.path.dirname(sys.executable), "mavproxy.py")
        self.proc = subprocess.Popen(
            [sys.executable, exe, f"--master={master}", "--source-system=255", "--nowait",
             "--default-modules=cmdlong,mode,arm,param"],
            cwd=workdir, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, bufsize=1)
        self.lines = queue.Queue()
        self.transcript = open(os.path.join(workdir, "mavproxy.log"), "w")
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.transcript.write(line)
            self.transcript.flush()
            self.lines.put(line)
        self.lines.put(None)

    def send(self, command):
        self.transcript.write(f">>> {command}\n")
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def expect(self, pattern, timeout_s):
        """The first output line matching `pattern` (a regex) within the deadline."""
        end = time.monotonic() + timeout_s
        rx = re.compile(pattern)
        while True:
            left = end - time.monotonic()
            if left <= 0:
                say("timeout", waiting_for=pattern)
                self.close()
                sys.exit(1)
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                continue
            if line is None:
                say("mavproxy_exited", waiting_for=pattern)
                sys.exit(1)
            m = rx.search(line)
            if m:
                return m

    def local_position(self):
        """(x, z, vx) from MAVProxy's `status LOCAL_POSITION_NED`."""
        self.send("status LOCAL_POSITION_NED")
        m = self.expect(r"LOCAL_POSITION_NED \{.*x : ([-\d.e]+), y : [-\d.e]+, z : ([-\d.e]+), vx : ([-\d.e]+)", 5)
        return float(m.group(1)), float(m.group(2)), float(m.group(3))

    def poll(self, what, cond, timeout_s):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            p = self.local_position()
            if cond(p):
                return p
            time.sleep(0.1)
        say("timeout", waiting_for=what)
        self.close()
        sys.exit(1)

    def close(self):
        try:
            self.send("exit")
            self.proc.wait(timeout=5)
        except Exception:
            self.proc.kill()


def main(master, workdir):
    mp = Mavproxy(master, workdir)
    mp.expect(r"Detected vehicle 1:1", 15)
    say("discovered")
    m = mp.expect(r"Received (\d+) parameters", 15)
    say("parameters", count=int(m.group(1)))

    # MAVProxy queues the PARAM_SET; read the parameter back until the vehicle reports it.
    mp.send("param set GUID_TIMEOUT 1.5")
    for _ in range(10):
        mp.send("param fetch GUID_TIMEOUT")
        value = float(mp.expect(r"GUID_TIMEOUT = ([\d.]+)", 5).group(1))
        if value == 1.5:
            break
        time.sleep(0.2)
    say("param_set", guid_timeout=value)

    mp.send("mode GUIDED")
    mp.expect(r"Mode GUIDED", 5)
    mp.send("arm throttle")
    mp.expect(r"^ARMED", 5)
    say("armed")
    mp.send("takeoff 1")
    mp.expect(r"NAV_TAKEOFF: ACCEPTED", 5)
    x0, z, _ = mp.poll("1 m altitude", lambda p: -p[1] > 0.9, 20)
    say("took_off", altitude_m=-z)

    mp.send("velocity 0.5 0 0")
    t0 = time.monotonic()
    mp.poll("moving north", lambda p: p[2] > 0.3, 5)
    x1, _, _ = mp.poll("stopped again (GUID_TIMEOUT)", lambda p: abs(p[2]) < 0.05 and p[0] - x0 > 0.2, 10)
    say("flew_north", north_m=x1 - x0, stopped_after_s=time.monotonic() - t0)

    mp.send("mode LAND")
    mp.expect(r"Mode LAND", 5)
    mp.expect(r"^DISARMED", 30)
    _, z, _ = mp.local_position()
    say("landed", altitude_m=-z)
    mp.close()
    say("done")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
