# The paper's experiment (scenarios/ngsim.yaml) under message falsification by an insider, no
# defence (docs/security.md; docs/faults.md, "Attacks"). From 60 s for 10 s ECU 2 (compromised)
# reports in its V2V_BSM_2 an acceleration 6 m/s^2 above the one it commands; vehicle 2 itself
# drives as before. Vehicle 3 (hop 1) and vehicle 4 (hop 2) feed the false acceleration forward
# from 60.1 s and close in on their predecessors.
# Expected: vehicle 3 hits vehicle 2 at 66.8 s and vehicle 4 hits vehicle 3 at 68.6 s; all 20
# seeds collide (benchmarks/results/security_table.md). Authentication cannot stop it: with
# security.enabled ECU 2 signs its lie with its own key and the run is the same, no frame
# rejected.
# The same attack with misbehaviour detection: attack-falsify-detect.yaml.
name: attack-falsify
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
  - {kind: falsify, message: V2V_BSM_2, offset: {Accel: 6.0}, start: 60.0, duration: 10.0}
