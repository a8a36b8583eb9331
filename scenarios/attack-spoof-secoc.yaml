# attack-spoof.yaml with authentication (security.enabled: the SecOC profile cmac40-fv16 on the
# commands and the V2V frames; docs/security.md). The attacker has no key: each forged
# ECU_AccelCmd_3 is followed by a forged SEC_AccelCmd_3 with a random MAC, which fails; ECU 3's
# real command and its SEC_AccelCmd_3 come after them and verify. The plant applies the first
# authenticated command of a step and rejects the forgery at the end of the step (a mac_reject
# each step, 100; summary.json security.mac_rejected_commands).
# Expected: the trajectory of scenarios/ngsim.yaml byte for byte, no collision in any of 20 seeds
# (benchmarks/results/security_table.md).
name: attack-spoof-secoc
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
  - {kind: spoof, message: ECU_AccelCmd_3, offset: {AccelCmd: 3.0}, start: 60.0, duration: 10.0}
security:
  enabled: true   # SecOC profile cmac40-fv16 on ECU_AccelCmd and V2V_BSM, bench keys from the seed
