"""Seeing a run: the live 3D view in the browser (:mod:`ippo_ctrl.view.live`, on viser: the ``view`` extra),
per-cycle telemetry in MCAP (:mod:`ippo_ctrl.view.record`, the ``record`` extra) and reading it back
(:mod:`ippo_ctrl.view.replay`); channels and schemas in ``docs/telemetry.md``, the view in ``docs/view.md``.

The deployable core (robot, scene, policy, safety, control) never imports this package; the loops that record
or show (:class:`~ippo_ctrl.hardware.ControlLoop`, :class:`~ippo_ctrl.sim.closed_loop.ClosedLoop`) import it
only when asked to. Importing the package itself imports neither ``mcap``, ``rosbags`` nor ``viser``.
"""
