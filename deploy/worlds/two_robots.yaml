# The demo arena with two Khepera IIIs (docs/worlds.md, "Several robots"): one
# starts where the demo's robot does, the other in the opposite corner. They
# collide with each other and see each other with their IR sensors.
name: two_robots
arena: {size: [1.0, 0.8], wall_thickness: 0.02, height: 0.10}
obstacles:
  - {type: box, center: [0.30, 0.55], size: [0.16, 0.08], yaw_deg: 20}
  - {type: cylinder, center: [0.70, 0.30], radius: 0.05}
  - {type: polygon, points: [[0.62, 0.58], [0.82, 0.62], [0.74, 0.72]]}
  - {type: box, center: [0.80, 0.08], size: [0.06, 0.06], red: 0.4}
robots:
  - {id: k3a, pose: [0.20, 0.20, 30]}
  - {id: k3b, pose: [0.88, 0.45, 150]}
