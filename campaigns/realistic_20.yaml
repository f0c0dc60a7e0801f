# 20 flights of the realistic world (maps/windy_rectangle: lidar, an EKF on GNSS, 30 ms rotor
# lag, a 10 % mass error): noise seeds, a mean wind of up to 6 m/s from any direction with
# 0.5-1.5 m/s gusts, and 1-3 posts the planner does not know, anywhere the vehicle may go.
#   drake-gnc campaign campaigns/realistic_20.yaml --out reports/campaign_realistic_20
mission: ../maps/windy_rectangle/mission.yaml
runs: 20
seed: 2
vary:
  seed: {uniform_int: [0, 1000000]}
  wind.mean: {polar: [0.0, 6.0]}
  wind.gust_std: {uniform: [0.5, 1.5]}
  obstacles: {random_cylinders: {count: [1, 3], radius: [0.2, 0.4], height: [1.0, 3.0]}}
