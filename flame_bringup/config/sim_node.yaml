# A simulated Panda for close_box environment 3, stepping in real time like a robot driver.
#   ./flame run flame_sim sim_node --ros-args -r __ns:=/robot_3 --params-file flame_bringup/config/sim_node.yaml
/**:
  ros__parameters:
    task: close_box
    env_id: 3
    mode: realtime
    image_size: 64
    joint_prefix: panda_
