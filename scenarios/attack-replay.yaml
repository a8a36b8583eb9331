# The paper's experiment (scenarios/ngsim.yaml) under a replay attack, no defence
# (docs/security.md; docs/faults.md, "Attacks"). From 60 s for 20 s an attacker node records every
# ECU_AccelCmd_3 and, right after each SIM_Sync, sends again the one of 16 steps (1.6 s) before,
# byte for byte: its E2E CRC is right and its 4-bit counter, (k - 16) mod 16, is step k's. The
# plant applies it (ECU 3's real command is its command_conflict, 200): vehicle 3 drives on
# commands 1.6 s old, a delay in its loop under which its spacing error swings wider and wider
# (-0.8 m, +8.7 m, ...).
# Expected: vehicle 3 drives into vehicle 2 at 78.5 s; all 20 seeds collide
# (benchmarks/results/security_table.md).
# (A replay of fewer than 16 steps carries a stale counter and E2E refuses it.)
# The same attack with authentication: attack-replay-secoc.yaml.
name: attack-replay
seed: 1
dt: 0.1
duration: 240.0
platoon:
  followers: 9
  vehicle_length: 5.0
leader:
  profile: data/ngsim_i80_leader.csv
controller:
  policy: dift            # dift | fift
  discretisation: exact   # exact | literal (the paper's eq. 19 as printed; unstable for ACC)
  h_d: 1.0
  L: 5.0
  w: {CACC1: 0.8, CACC2: 0.8, CACC3: 0.9, ACC: 1.45}
channel:
  # Distance-dependent delivery ratio (Nakagami m = 3) with ambient interference: the paper
  # only says "a statistical model ... a function of distance" (its ref. [14]). R = 40 m and
  # 1 % loss per other transmitter within 100 m make one-hop links fail ~10 % and two-hop
  # links ~25 % of the time at the platoon's spacings, so every mode occurs.
  loss: {model: distance, range_m: 40.0, m: 3, interference: 0.01, interference_range_m: 100.0}
  outages: []
bus:
  interface: hub
timing:
  mode: lockstep
dbc: ../dbc/platoon.dbc
faults:
  - {kind: replay, message: ECU_AccelCmd_3, steps_back: 16, start: 60.0, duration: 20.0}
