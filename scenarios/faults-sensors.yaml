# Radar faults on the NGSIM run (docs/faults.md), lockstep. The plant sends the radar frames
# with Valid = 0 (dropout) or with noise added; the ECU decides what to do with them.
#   10 s, 0.3 s: radar_dropout of vehicle 3, within the ECUs' 0.5 s sensor timeout. ECU 3
#                dead-reckons the range from the last valid frame (range + range rate x T per
#                step): radar_hold_on at 10.0 s, radar_hold_off at 10.3 s, no mode change.
#   20 s, 2 s:   radar_dropout of vehicle 6, beyond the timeout. Dead reckoning for 0.5 s, then
#                mode_switch to FAULT at 20.5 s: ECU 6 ramps its command at 2.5 m/s^3 to -2 m/s^2.
#                The radar returns at 22 s: ECU 6 leaves FAULT and ramps from the applied
#                acceleration to the controller's output (transfer_on ... transfer_off).
#                Vehicles 7..9 follow the braking 6 with their own radar and V2V.
#   30 s, 20 s:  radar_noise on vehicle 5 (sigma 0.5 m on the range, 0.1 m/s on the range rate).
#                Only fault_start/fault_end: the frames are valid, so ECU 5 uses them as they are;
#                its commands get noisier (larger spacing and speed errors of 5 and behind).
# Expected: no collision.
name: faults-sensors
seed: 1
dt: 0.1
duration: 60.0
platoon: {followers: 9, vehicle_length: 5.0}
leader: {profile: data/ngsim_i80_leader.csv}
# The paper's L = 5 m equals the 5 m vehicle length: a 0 m standstill gap, so any stop to
# standstill ends in contact. L = 7 m leaves a 2 m gap at standstill.
controller: {policy: dift, discretisation: exact, h_d: 1.0, L: 7.0}
channel:
  loss: {model: distance, range_m: 40.0, m: 3, interference: 0.01, interference_range_m: 100.0}
faults:
  - {kind: radar_dropout, vehicle: 3, start: 10.0, duration: 0.3}
  - {kind: radar_dropout, vehicle: 6, start: 20.0, duration: 2.0}
  - {kind: radar_noise, vehicle: 5, start: 30.0, duration: 20.0, sigma_range: 0.5, sigma_rate: 0.1}
failsafe:
  plant: {hold_s: 0.3, decel: 2.0, jerk: 2.5}
  ecu: {sensor_timeout_s: 0.5, decel: 2.0, max_jerk: 2.5}
bus: {interface: hub}
timing: {mode: lockstep}
dbc: ../dbc/platoon.dbc
