"""The controller over Zenoh: its clients of the actuator and of the bench (the lockstep loop), a
composite port over several suppliers, selection among suppliers, substitution of a replaced
actuator, and resuming a stored contract."""
