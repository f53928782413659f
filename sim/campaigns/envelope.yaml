# The flight envelope of rotor faults: every single and double fault on a 0.1 grid of
# effectiveness (0, 0.1, ..., 0.9 per faulty rotor; 4 x 10 + 6 x 100 = 640 patterns), all
# faulty rotors failing at once at 1 s out of a noise-free hover at 5 m over the ground,
# with the proposed controller on the packaged Clover 4.2; 6 s per flight (5 s after the
# fault, of which the last 2 s give the steady yaw rate). Patterns with no hover end in a
# touchdown: an emergency descent's ('landed') or a fall's ('fell'). The four complete losses of one rotor (m_i = 0) are
# listed explicitly: the grid's 0 nodes, flown once (duplicates are dropped).
schema: campaign
version: 1
name: envelope
description: "single and double faults on a 0.1 grid plus the four complete losses, at once at 1 s, hover at 5 m over the ground, proposed"
base: fault_over_ground
duration_s: 6.0
fault_time_s: 1.0
timeout_s: 120.0
faults:
  patterns:
    - [0.0, 1.0, 1.0, 1.0]
    - [1.0, 0.0, 1.0, 1.0]
    - [1.0, 1.0, 0.0, 1.0]
    - [1.0, 1.0, 1.0, 0.0]
  grids:
    - {faulty_rotors: 1, low: 0.0, high: 0.9, step: 0.1}
    - {faulty_rotors: 2, low: 0.0, high: 0.9, step: 0.1}
timing:
  - {mode: simultaneous}
initial:
  - {name: hover, position_m: [0.0, 0.0, 5.0]}  # 5 m over the base's ground
controllers:
  - {variant: proposed}
