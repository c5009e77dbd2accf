# The best tracker found for a UE at walking and AGV speed (issue 29), beside the paper's rule,
# which stays the default (deploy/mobility.yaml):
#   ris-testbed simulate --config deploy/mobility-tracking.yaml --out out/tracking
# - the UE triggers 3 dB above P_TS (scan.trigger_margin_db), or earlier when its power's slope
#   would take it there within 50 ms (scan.trigger_lookahead_s): it probes before the link drops,
#   the more often the faster its power falls;
# - each measurement is a sequential test (scan.sequential_readings): one reading decides when it
#   is 0.5 dB or more from the kept power (or the trigger level), else the rest of the 5 are read;
# - the controller runs `predict`: the codeword 5 ahead of the kept one (in azimuth, in the direction
#   the kept codewords have been moving) first, then behind, twice as far, nearer and farther; an
#   adaptation ends as soon as the UE is above the trigger level (controller.early_stop).
# Measured (docs/algorithms.md, "predict"): mean outage over seeds 1-8 at lab timings on the default
# scenario, and the sweep that produced the README table: python -m ris_testbed.tracking_sweep.
scan:
  mode: continuous
  hold_period_s: 0.01
  trigger_margin_db: 3.0
  trigger_lookahead_s: 0.05
  sequential_readings: 1
  sequential_margin_db: 0.5
controller:
  algorithm: predict
  early_stop: true
  predict:
    lead_codewords: 5
    elevation_probes: false
experiment:
  thresholds_dbm: [-60.0]
  speeds_m_s: [0.1, 0.3, 0.5, 1.0, 1.5, 2.0, 3.0]
  algorithms: [predict, codebook, track]
network:
  # As deploy/testbed.yaml: `simulate` reads no key; the daemons (and `demo`, which makes one in its
  # run directory when this file is missing) authenticate with what `ris-testbed keygen` writes.
  key_file: ~/.config/ris-testbed/testbed.key
  require_auth: true
  monitor: {host: 127.0.0.1, port: 47814}  # `ris-testbed watch --config` this file (as deploy/testbed.yaml)
