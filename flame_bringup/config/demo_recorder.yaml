# Ten expert demonstrations of close_box environment 3, next to a lockstep sim node in /robot_3.
#   ./flame run flame_client demo_recorder --ros-args -r __ns:=/robot_3 \
#       --params-file flame_bringup/config/demo_recorder.yaml
/**:
  ros__parameters:
    task: close_box
    env_ids: [3]
    demos: 10
    bag_root: bags
    step_timeout: 10           # seconds; an integer is a valid float
