session: wallcount
nodes:
  sim:
    kind: sim
    ends_session: true
    config:
      world: ../../../deploy/worlds/demo.yaml   # relative to this file's folder
      duration_s: 30
      seed: 1
      consumers: [walls]   # paced by walls: it must publish Progress
  walls:
    kind: wallcount
    config: {threshold: 200}
