ego_speed: 18.0
lidar_pose: [30.0, -8.0, 4.9, 0.0, -90.0, 0.0]
true_ego_pos: [30.0, -8.0, 0.0, 0.0, -90.0, 0.0]
predicted_ego_pos: [30.0, -8.0, 0.0, 0.0, -90.0, 0.0]
vehicles:
  2210:
    angle: [0.0, 30.0, 0.0]
    center: [0.0, 0.0, 0.8]
    extent: [2.2, 0.9, 0.8]
    location: [15.0, 5.0, 0.0]
    speed: 20.0
