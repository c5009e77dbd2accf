# The paper's scenario (Table III) and scan (Section IV): the embedded defaults, spelled out.
# Every key is validated: an unknown key, a wrong type or an out-of-range value stops with one line
# naming the key. See docs/config.md for each key's meaning.
scenario:
  frequency_hz: 23.8e9          # f
  noise_dbm: -90.0              # P_N of eq. (3), also the emulated sounder's per-sample noise
  bs:
    position_m: [1.5, -1.09, 0.0]   # a, |a| = 1.86 m
    aim_m: [0.0, 0.0, 0.0]          # the horn points at the RIS centre
    power_dbm: 10.0                 # P_BS
    gain_db: 19.0                   # G_BS
  ue:
    gain_db: 3.2                    # G_UE, vertically polarised monopole
    pattern_q: 0.0                  # omnidirectional in elevation
  ris:
    layout: hexagonal-127
    element_spacing_m: 0.0087       # d
    element_size_m: [0.0066, 0.0066]  # d_y, d_z
    element_pattern_q: 1.0          # cos(theta): projected aperture
    alphabet:                       # active mode, 1 bit
      - {amplitude: 1.25, phase_deg: 0.0}
      - {amplitude: 0.0, phase_deg: 0.0}
    off_state: {amplitude: 0.0, phase_deg: 0.0}   # what a powered-off RIS reflects
  impairments:
    amplitude_std_db: 0.0
    phase_std_deg: 0.0
    failed_elements: 0.0            # share of elements stuck in one state
    seed: 0
scan:
  origin_m: [0.34, 0.0, 0.0]        # 30 x 46 points at 2 cm: x = 34..92 cm, y = 0..90 cm, z = 0
  step_m: 0.02
  points: [30, 46]
  order: serpentine
  repeats: 5                        # readings averaged per measurement
  mode: stop_and_go                 # continuous: the UE moves while the loop runs (docs/config.md)
  speed_m_s: 0.1                    # continuous: speed along the serpentine
  trajectory_file: null             # continuous: CSV t_s,x_m,y_m,z_m instead (its times rule)
  hold_period_s: 0.01               # continuous: time between measurements above the trigger level
  trigger_margin_db: 0.0            # continuous: trigger below P_TS + margin (0 = the paper's rule)
experiment:
  thresholds_dbm: [-75.0, -70.0, -65.0, -60.0]
  mc_iterations: 100
  seed: 1
  algorithms: [all]                # every built-in algorithm (see docs/algorithms.md)
  speeds_m_s: []                    # continuous: speeds simulate sweeps; empty = scan.speed_m_s
controller:
  algorithm: algorithm1
  max_trials: 100                   # I
  early_stop: false
  resume_order: false
  seed: 1
  bs_offset_m: [0.0, 0.0, 0.0]      # BS position error of the controller's belief (codebook)
  codebook:                         # see docs/algorithms.md
    region_m: []                    # [[x0, x1], [y0, y1], [z0, z1]]; empty = the scan area +- margin_m
    margin_m: 0.05
    angle_step_deg: 1.0             # candidate directions (azimuth and elevation)
    range_points: 4                 # candidate ranges, geometric over the region
    coarse_step_deg: 6.0            # first pass of the tournament
    refine: marginal                # marginal | subgroups | none
    cache_dir: null                 # null = $RIS_TESTBED_CACHE or ~/.cache/ris-testbed
    disk_cache: true
  partition:
    initial_fraction: 0.25          # share of elements the first random flip touches
  ue_timeout_s: 10.0                # UE silent mid-adaptation: abort and restore the kept configuration
  state_file: null                  # e.g. /var/lib/ris-testbed/controller.json
  track:                            # the track algorithm (docs/algorithms.md)
    max_local_trials: 8
    step_codewords: 4
    acquire_after_misses: 3
sounder:
  samples: 16
  seed: 2
emulator:
  timing_profile: auto              # auto = instant for stop_and_go, lab for continuous; or fast
  switching_time_s: null            # null = the profile's (docs/config.md, "Timing profiles")
  measurement_time_s: null          # per reading
  link_latency_s: null              # the UE-controller link, one way
  clock: emulated                   # continuous: emulated (reproducible) or wall (real time)
  positioner_speed_m_s: 0.0         # the xy table between stop-and-go points; 0 = instantaneous
network:
  emulator: {host: 127.0.0.1, port: 47810}
  controller: {host: 127.0.0.1, port: 47811}
  ue_agent: {host: 127.0.0.1, port: 47812}
  tool: {host: 127.0.0.1, port: 47813}   # where `ris-testbed status` listens for replies
  monitor: {host: 127.0.0.1, port: 47814}  # where `ris-testbed watch` listens; until one greets them
                                          # the daemons send it nothing (null host: no telemetry at all)
  rto_s: 0.05
  max_tries: 8
  peer_timeout_s: 60.0
  key_file: ~/.config/ris-testbed/testbed.key   # what `ris-testbed keygen` writes (mode 0600); HMAC-SHA256
  key_env: null
  require_auth: true                # drop every datagram without a valid tag (false: explicitly unauthenticated)
  event_loop: asyncio               # uvloop (pip install 'ris-testbed[fast]') is faster; auto = if installed
limits:
  max_array_bytes: 4294967296       # 4 GiB: the largest array a scan, layout or codebook may need
drivers:
  ris: {type: emulator}
  power_sensor: {type: emulator}
  positioner: {type: emulator}
