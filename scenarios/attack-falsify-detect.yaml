# attack-falsify.yaml with misbehaviour detection (security.misbehaviour; docs/security.md): each
# ECU checks its predecessor's BSMs against its own radar (position, and the acceleration over a
# window of 10 steps). The first false BSM (of 60 s, received at 60.1 s) disagrees with ECU 3's
# range rate by about 6 m/s^2: ECU 3 distrusts ECU 2 at once (v2v_distrust at 60.1 s, one step
# after the attack's start) and counts its link as down until 20 consistent steps after the lie
# (v2v_trust at 72.9 s). Vehicle 3 keeps its distance.
# Only hop 1 can be checked (the radar sees i-1, not i-2): vehicle 4 still gets the lie as its
# hop-2 frame and feeds it forward. Expected: no collision with this seed, but vehicle 4 comes
# within 0.11 m of vehicle 3; over 20 seeds vehicle 4 hits vehicle 3 in 11, vehicle 3 never hits
# vehicle 2 (benchmarks/results/security_table.md).
name: attack-falsify-detect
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
security:
  misbehaviour: {enabled: true}   # each ECU checks its predecessor's BSMs against its own radar
