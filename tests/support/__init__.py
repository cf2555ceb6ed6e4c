"""What the tests share: console scripts run as a user runs them, small random-weight parts,
the PIPER emulator's set-up, disk faults, and a synthetic task for the learner."""
