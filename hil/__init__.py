"""Hardware-in-the-loop rigs: stand-ins for real robots that the unmodified vendor libraries talk to.

* :mod:`hil.ur_sim`: a simulated UR e-Series controller on loopback that speaks RTDE (port 30004), a
  minimal dashboard (port 29999) and the script port (30003), and emulates the control script that
  ``ur-rtde``'s ``RTDEControlInterface`` uploads (servoJ, speedJ, the stops, the watchdog), with fault injection
  (protective stop, emergency stop, stalled outputs, dropped connections). ``python -m hil.ur_sim --help``;
  :class:`hil.ur_sim.URSimProcess` runs it in a child process (needed in-process with ``ur-rtde``, whose
  blocking calls hold the GIL).
* :mod:`hil.can_drives`: simulated CiA 402 drives on a python-can bus (``python -m hil.can_drives --help``).

Nothing here is imported by ``ippo_ctrl``; the rigs may import the library, never the other way round. The
submodules are not imported here, so ``python -m hil.ur_sim`` runs cleanly.
"""
