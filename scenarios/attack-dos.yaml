# The paper's experiment (scenarios/ngsim.yaml) on the CAN medium (bus.medium: can: ISO 11898-1
# arbitration by identifier, frame times; docs/can-timing.md) under a denial-of-service flood
# (docs/security.md; docs/faults.md, "Attacks"). From 60 s for 5 s an attacker node keeps a frame
# of ID 0x000, the highest priority, always pending: it wins every arbitration and no vehicle
# frame is carried. Every command misses each step (450 deadline_miss); the plant holds each
# vehicle's last command 0.3 s, then brakes it at 2 m/s^2 (fallback_decel at 60.3 s). The
# followers are (nearly) stopped at 65 s, vehicle 1 25.6 m behind the leader, which drives on.
# When the flood ends, the frames queued meanwhile go out by priority, stale (387 stale_commands),
# and the followers catch up.
# Expected: vehicle 1 hits the leader at 74.5 s: it closes the gap at the 3 m/s^2 actuator limit,
# and its ECU's bumpless-transfer ramp (on since its limited command was not applied as sent) lets
# its braking grow by only 2.5 m/s^3 (failsafe.ecu.max_jerk); 19 of 20 seeds collide
# (benchmarks/results/security_table.md).
# No defence in this issue; the flood needs bus.medium: can (the ideal medium, the default, has no
# bandwidth to exhaust).
name: attack-dos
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
  medium: can   # ISO 11898-1 arbitration by ID, frame times (docs/can-timing.md)
timing:
  mode: lockstep
dbc: ../dbc/platoon.dbc
faults:
  - {kind: dos_flood, start: 60.0, duration: 5.0}
