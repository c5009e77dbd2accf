# Base config of the README's campaign figure (ris-testbed campaign; docs/campaigns.md): the
# paper's scenario and P_TS = -60 dBm on a coarser grid over the same area (345 positions instead
# of 1380) to keep 100 points cheap, the four built-in algorithms.
scan:
  step_m: 0.04
  points: [15, 23]
experiment:
  algorithms: [algorithm1, codebook, adaptive_partition, random_max]
  thresholds_dbm: [-60]
