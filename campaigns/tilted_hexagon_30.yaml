# 30 flights of tilted_hexagon (rows at an angle, the paper's sensors): noise seeds, a mean
# wind of up to 4 m/s from any direction, and 1-3 posts the planner does not know, anywhere
# the vehicle may go. Integral action is on by default in air (docs/controller.md [integral]).
#   drake-gnc campaign campaigns/tilted_hexagon_30.yaml --out reports/campaign_hexagon_30
mission: ../maps/tilted_hexagon/mission.yaml
runs: 30
seed: 1
vary:
  seed: {uniform_int: [0, 1000000]}
  wind.mean: {polar: [0.0, 4.0]}
  obstacles: {random_cylinders: {count: [1, 3], radius: [0.2, 0.4], height: [1.0, 3.0]}}
