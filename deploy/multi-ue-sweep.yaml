# The several-UE sweep of the README (issue 30): up to eight UEs on crossing paths through the
# paper's scan area at 0.3 m/s, lab timings (emulator.timing_profile: auto = lab for a continuous
# scan), the paper's algorithm and rule. simulate runs the first N UEs for each N of
# experiment.ues_counts under each mode of experiment.sharing_modes, one run directory per point:
#   ris-testbed simulate --config deploy/multi-ue-sweep.yaml --out out/multi-ue-sweep
# The first three UEs are deploy/multi-ue.yaml's (which the daemons run with three ue-agents).
# The README's table is ris_testbed/multi_ue_sweep.py over sounder and controller seeds 1-4.
scan:
  mode: continuous
  hold_period_s: 0.01
experiment:
  thresholds_dbm: [-60.0]
  algorithms: [algorithm1]
  ues_counts: [1, 2, 4, 8]
  sharing_modes: [joint, time_shared]
controller:
  joint_rule: no_ue_worse
  slot_s: 0.1
ues:
  # the diagonals, the middle lines and four more lines of the 0.58 m x 0.90 m scan area, in
  # opposite directions in pairs: every path crosses most of the others
  - {id: agv1, points_m: [[0.34, 0.00, 0.0], [0.92, 0.90, 0.0]], speed_m_s: 0.3}
  - {id: agv2, points_m: [[0.92, 0.00, 0.0], [0.34, 0.90, 0.0]], speed_m_s: 0.3}
  - {id: hand, points_m: [[0.63, 0.90, 0.0], [0.63, 0.00, 0.0]], speed_m_s: 0.3}
  - {id: cart, points_m: [[0.34, 0.45, 0.0], [0.92, 0.45, 0.0]], speed_m_s: 0.3}
  - {id: arm1, points_m: [[0.44, 0.00, 0.0], [0.44, 0.90, 0.0]], speed_m_s: 0.3}
  - {id: arm2, points_m: [[0.82, 0.90, 0.0], [0.82, 0.00, 0.0]], speed_m_s: 0.3}
  - {id: tray, points_m: [[0.92, 0.20, 0.0], [0.34, 0.70, 0.0]], speed_m_s: 0.3}
  - {id: scan, points_m: [[0.34, 0.20, 0.0], [0.92, 0.70, 0.0]], speed_m_s: 0.3}
network:
  # As deploy/multi-ue.yaml: `simulate` reads no key; daemons would authenticate with what
  # `ris-testbed keygen` writes.
  key_file: ~/.config/ris-testbed/testbed.key
  require_auth: true
  monitor: {host: 127.0.0.1, port: 47814}  # `ris-testbed watch --config` this file (as deploy/testbed.yaml)
