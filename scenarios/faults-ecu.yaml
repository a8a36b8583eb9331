# ECU faults on the NGSIM run (docs/faults.md): ECU 4 crashes at 60 s (its process is killed),
# ECU 6 hangs for 2 s at 90 s (SIGSTOP/SIGCONT), ECU 2 is killed at 120 s and restarted 3 s later.
# Expected: vehicle 5 switches to CACC3 and vehicle 6 to CACC2 one step after the crash (then
# ACC whenever the distance loss model drops the longer links); the plant holds vehicle 4's last
# command for 0.3 s, then brakes it at 2 m/s^2 to standstill, and 5..9 stop behind it (closest:
# vehicle 5, about 1.5 m). So the hang of ECU 6 at 90 s happens at standstill. Vehicle 2's new
# ECU ramps its command from the applied acceleration (transfer from 123.0 s, no jump); its
# commands then reach the +3 m/s^2 actuator limit (accel_limited events at 125.0 s and 127.1 s),
# and the 13 m/s^3 in summary.json failsafe.max_jerk_mps3 for vehicle 2 is a later mode switch
# with a large spacing error. Nobody collides, and nobody rolls backwards at standstill.
name: faults-ecu
seed: 1
dt: 0.1
duration: 150.0
platoon: {followers: 9, vehicle_length: 5.0}
leader: {profile: data/ngsim_i80_leader.csv}
# The paper's L = 5 m equals the 5 m vehicle length: a 0 m standstill gap, so any stop to
# standstill ends in contact. L = 7 m leaves a 2 m gap at standstill (docs/faults.md).
controller: {policy: dift, discretisation: exact, h_d: 1.0, L: 7.0}
channel:
  loss: {model: distance, range_m: 40.0, m: 3, interference: 0.01, interference_range_m: 100.0}
faults:
  - {kind: ecu_crash, vehicle: 4, start: 60.0}
  - {kind: ecu_hang, vehicle: 6, start: 90.0, duration: 2.0}
  - {kind: ecu_restart, vehicle: 2, start: 120.0, duration: 3.0}
failsafe:
  plant: {hold_s: 0.3, decel: 2.0, jerk: 2.5}
  ecu: {sensor_timeout_s: 0.5, decel: 2.0, max_jerk: 2.5}
bus: {interface: hub}
timing: {mode: lockstep}
dbc: ../dbc/platoon.dbc
