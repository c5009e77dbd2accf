# Per-element phase error against the gap to the optimum, over 20 draws of the impairments:
#   ris-testbed campaign --config deploy/campaign/phase-error-base.yaml \
#     --grid deploy/campaign/phase-error-grid.yaml --replicate scenario.impairments.seed --out out/campaign
scenario.impairments.phase_std_deg: [0, 10, 20, 30, 45]
scenario.impairments.seed: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20]
