ego_speed: 0.0
lidar_pose: [0.0, 0.0, 1.9, 0.0, 0.0, 0.0]
true_ego_pos: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
vehicles:
  7:
    angle: [0.0, 0.0, 0.0]
    center: [0.0, 0.0, 0.0]
    extent: [2.0, 1.0, 0.8]
    location: [12.0, 2.0, 0.8]
    obj_type: Car
  8:
    angle: [0.0, 90.0, 0.0]
    center: [0.0, 0.0, 0.0]
    extent: [0.9, 0.4, 0.9]
    location: [6.0, -4.0, 0.9]
    obj_type: MotorcyleRider
  9:
    angle: [0.0, 45.0, 0.0]
    center: [0.0, 0.0, 0.0]
    extent: [5.0, 1.5, 1.6]
    location: [-15.0, 8.0, 1.6]
    obj_type: ConcreteTruck
