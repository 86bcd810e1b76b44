"""``python -m hil.ur_sim``: serve a simulated UR controller until interrupted (:func:`hil.ur_sim.process.main`)."""

from hil.ur_sim.process import main

if __name__ == "__main__":
    raise SystemExit(main())
