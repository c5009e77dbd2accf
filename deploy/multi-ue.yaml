# Several mobile UEs on one RIS (issue 30): three UEs on crossing paths through the paper's scan
# area at 0.3 m/s, continuous mobility, the lab timings (emulator.timing_profile: auto = lab for a
# continuous scan). One configuration for all of them by default; the key that picks the other
# way of sharing the surface is controller.sharing (joint | time_shared).
#   ris-testbed simulate --config deploy/multi-ue.yaml --out out/multi-ue
# timeline.csv has one row per measurement of each UE, with its ue_id; summary.json's `ues` block
# has each UE's outage, median and p10 power beside its own oracle (the exact optimum on its path).
# With the daemons: one channel-emulator and one ris-controller serve every UE listed, and each UE
# is its own process, `ue-agent --config deploy/multi-ue.yaml --ue agv1 --out out/agv1` (its path,
# threshold and port from its entry; its timeline.csv ends with a ue_id column, as simulate's).
# With emulator.clock: emulated (the default) the daemons share the emulator's virtual clock and write
# simulate's rows in either mode (docs/protocol.md §4.7b); with wall each runs on its own clock.
scan:
  mode: continuous
  hold_period_s: 0.01
experiment:
  thresholds_dbm: [-60.0]
  algorithms: [algorithm1]
controller:
  sharing: joint        # or time_shared: a slot of controller.slot_s per UE
  joint_rule: no_ue_worse
  slot_s: 0.1
ues:
  # the diagonals and the middle line of the 0.58 m x 0.90 m scan area: they cross at its centre
  - {id: agv1, points_m: [[0.34, 0.00, 0.0], [0.92, 0.90, 0.0]], speed_m_s: 0.3, threshold_dbm: -60.0, port: 47820}
  - {id: agv2, points_m: [[0.92, 0.00, 0.0], [0.34, 0.90, 0.0]], speed_m_s: 0.3, threshold_dbm: -60.0, port: 47821}
  - {id: hand, points_m: [[0.63, 0.90, 0.0], [0.63, 0.00, 0.0]], speed_m_s: 0.3, threshold_dbm: -60.0, port: 47822}
network:
  # As deploy/mobility.yaml: `simulate` reads no key; the daemons authenticate with what
  # `ris-testbed keygen` writes.
  key_file: ~/.config/ris-testbed/testbed.key
  require_auth: true
  monitor: {host: 127.0.0.1, port: 47814}  # `ris-testbed watch --config` this file (as deploy/testbed.yaml)
