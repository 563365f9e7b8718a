# The `default` preset's eight robots in one fleet-host process (flame_client fleet): robot_0 …
# robot_7, each on the bags of its own environment, {i} filled in per robot.
#   ./flame run flame_client fleet --ros-args -r __node:=fleet_0 \
#       --params-file flame_bringup/config/fleet_default.yaml
/**:
  ros__parameters:
    client_id: robot_{i}
    first: 0
    count: 8
    client_app: flame_client.apps.bc:app
    task: close_box
    node_config: "bag-dir='bags/close_box/env_{i}' image-size=64"
    max_running: 2
    torch_threads: 1
