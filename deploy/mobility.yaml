# The continuous-mobility sweep of the README (issue 18): the paper's scenario and scan area,
# the UE moving along the serpentine at every speed below, P_TS = -60 dBm, the lab timings
# (emulator.timing_profile: auto = lab for a continuous scan; docs/config.md gives their sources).
#   ris-testbed simulate --config deploy/mobility.yaml --out out/mobility
# Tracking options beside the paper's rule: scan.trigger_margin_db and controller.early_stop
# (deploy/mobility-tracking.yaml); the fast hardware: emulator.timing_profile: fast.
scan:
  mode: continuous
  hold_period_s: 0.01
experiment:
  thresholds_dbm: [-60.0]
  speeds_m_s: [0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0]
  algorithms: [all]
network:
  # As deploy/testbed.yaml: `simulate` reads no key; the daemons (and `demo`, which makes one in its
  # run directory when this file is missing) authenticate with what `ris-testbed keygen` writes.
  key_file: ~/.config/ris-testbed/testbed.key
  require_auth: true
  monitor: {host: 127.0.0.1, port: 47814}  # `ris-testbed watch --config` this file (as deploy/testbed.yaml)
