# The aggregator of a `default`-preset run (./flame demo --preset default: 8 robots, close_box), as a
# ROS params file. Every key is described by `ros2 param describe /aggregator <name>`; the FLAME
# ServerApp's keys are README's "The aggregator" table.
#   ./flame run flame_server aggregator --ros-args --params-file flame_bringup/config/aggregator.yaml
/**:
  ros__parameters:
    strategy: fedavg           # the default preset's; FedAvgM with momentum would be, as a YAML mapping:
    #   strategy: fedavgm
    #   strategy_args:
    #     server_momentum: 0.9
    num_rounds: 8
    min_clients: 8
    round_timeout: 3600        # seconds; an integer is a valid float
    model_args: '{"image_size": 64}'   # a JSON-object parameter as a JSON string: taken too
    train_config: '{"local-epochs": 5, "batch-size": 32, "learning-rate": 0.001, "weight-decay": 0.00001}'
    evaluation:                # ... or as a YAML mapping (on the command line: -p evaluation.task:=close_box)
      task: close_box
      validation_envs: [400, 401, 402, 403, 404, 405, 406, 407, 408, 409]
      test_envs: [410, 411, 412, 413, 414, 415, 416, 417, 418, 419]
      bag_root: bags
      episodes: 5
      demos_per_env: 10
      max_steps: 300
    run_dir: runs/from-params-file
    heartbeat_timeout: 10
