"""The dashboard server (29999), minimal, mixed into :class:`URSimulator`.

It answers ``robotmode``, ``safetystatus``, ``safetymode``, ``programState``, ``running``, ``is in remote
control``, ``PolyscopeVersion``, ``get serial number``, ``get robot model``, ``unlock protective stop`` (clears a
protective stop, as on a real robot), ``close safety popup``, ``popup ...``, ``close popup``, ``power on``/``brake
release``/``power off``, ``stop``, ``quit``; anything else gets ``could not understand: '...'``.
"""

from __future__ import annotations

from hil.ur_sim.arm import SAFETY_BIT, _safety_mode
from hil.ur_sim.rtde import _Client


class DashboardServer:
    """The dashboard of :class:`~hil.ur_sim.simulator.URSimulator`, which mixes it in."""

    def _dashboard_answer(self, command: str) -> str:
        c = command.strip()
        low = c.lower()
        bits = self._safety_bits
        if low == "robotmode":
            return "Robotmode: RUNNING"
        if low in ("safetystatus", "safetymode"):
            names = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP"}
            names |= {6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT"}
            return f"{'Safetystatus' if low == 'safetystatus' else 'Safetymode'}: {names[_safety_mode(bits)]}"
        running = self.program_running
        if low == "programstate":
            return f"{'PLAYING' if running else 'STOPPED'} {self._program_name or '<unnamed>'}"
        if low == "running":
            return f"Program running: {'true' if running else 'false'}"
        if low == "is in remote control":
            return "true"
        if low == "polyscopeversion":
            return "URSoftware {}.{}.{}.{} (simulated)".format(*self.controller_version)
        if low == "unlock protective stop":
            if bits & (1 << SAFETY_BIT["protective_stopped"]):
                self.clear_faults()
                return "Protective stop releasing"
            return "Cannot unlock protective stop until 5s after occurrence"
        if low == "get serial number":
            return "20205500001"
        if low == "get robot model":
            return "UR5"
        if low == "close safety popup":
            return "closing safety popup"
        if low in ("power on", "power off", "brake release"):
            return {"power on": "Powering on", "power off": "Powering off", "brake release": "Brake releasing"}[low]
        if low == "stop":
            # "Stopped" also when nothing runs: ur-rtde stops its script, then sends "stop", and throws on any
            # other answer.
            self.stop_program("dashboard stop")
            return "Stopped"
        if low.startswith("popup "):
            return "showing popup"
        if low == "close popup":
            return "closing popup"
        return f"could not understand: '{c}'"

    def _serve_dashboard(self, client: _Client) -> None:
        client.sock.sendall(b"Connected: Universal Robots Dashboard Server\n")
        buffer = b""
        while self._running and not client.closed.is_set():
            chunk = client.sock.recv(1024)
            if not chunk:
                return
            buffer += chunk
            while b"\n" in buffer:
                line, buffer = buffer.split(b"\n", 1)
                command = line.decode(errors="replace").strip()
                self._say(f"dashboard: {command}")
                if command.lower() == "quit":
                    client.sock.sendall(b"Disconnected\n")
                    return
                client.sock.sendall(self._dashboard_answer(command).encode() + b"\n")
