# The paper's experiment (scenarios/ngsim.yaml) under a command-spoofing attack, no defence
# (docs/security.md; docs/faults.md, "Attacks"). From 60 s for 10 s an attacker node on the bus
# sends a forged ECU_AccelCmd_3 right after each SIM_Sync, before ECU 3 can answer: ECU 3's real
# command of the step before + 3 m/s^2, with a valid E2E header (the CRC-8 and the 4-bit counter
# are public). The plant applies the first valid command of a step: the forgery (2.91 m/s^2 in the
# first step, then the 3 m/s^2 actuator limit); ECU 3's own command is its command_conflict (100
# of them).
# Expected: vehicle 3 drives into vehicle 2 at 62.4 s (the model has no contact: it drives on
# through it) and vehicle 4 into vehicle 3 at 77.8 s; all 20 seeds collide
# (benchmarks/results/security_table.md).
# The same attack with authentication: attack-spoof-secoc.yaml.
name: attack-spoof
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
