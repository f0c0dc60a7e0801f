# 100 flights of flat_rectangle: noise seeds, a mean wind of up to 5 m/s from any direction
# (with the drag it brings), and 0-3 posts the planner does not know, in the corridors. The
# controller has integral action (k_i 40: docs/controller.md [integral]) against the drag.
#   drake-gnc campaign campaigns/flat_rectangle_100.yaml --out reports/campaign_flat_100
mission: ../maps/flat_rectangle/mission.yaml
runs: 100
seed: 0
vary:
  seed: {uniform_int: [0, 1000000]}
  controller.k_i: [40.0]
  wind.mean: {polar: [0.0, 5.0]}
  obstacles: {random_cylinders: {count: [0, 3], radius: [0.2, 0.4], height: [1.0, 3.0]}}
