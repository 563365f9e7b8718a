# One robot client of a `default`-preset run: robot_3 trains the BC policy on the bags of its
# environment (record them first: README, "Recording by hand").
#   ./flame run flame_client robot_client --ros-args -r __ns:=/robot_3 \
#       --params-file flame_bringup/config/robot_client.yaml
/**:
  ros__parameters:
    client_id: robot_3
    client_app: flame_client.apps.bc:app
    task: close_box
    env_id: 3
    node_config: "bag-dir='bags/close_box/env_3' image-size=64"
    heartbeat_period: 1        # seconds; an integer is a valid float
