# deploy/mobility.yaml with the tracking options: trigger 3 dB above P_TS, and end an adaptation
# as soon as the UE is above that level (controller.early_stop). Beside the paper's rule, which
# stays the default.
scan:
  mode: continuous
  hold_period_s: 0.01
  trigger_margin_db: 3.0
controller:
  early_stop: true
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
