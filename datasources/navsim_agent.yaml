# NAVSIM agent config for Mimir's live runtime (docs/navsim.md). Copy to
#   <navsim checkout>/navsim/planning/script/config/common/agent/mimir_agent.yaml
# next to the agent module copied to <navsim checkout>/navsim/agents/mimir_agent.py, then run
#   run_pdm_score.py agent=mimir_agent worker=sequential ...
# with `mimir launch --profile navsim` running on the same machine.
_target_: navsim.agents.mimir_agent.MimirAgent
_convert_: 'all'

preset: tiny            # the stack's checkpoint preset (tiny: camera 64x256, LiDAR BEV 64x64; paper: 256x1024, 256x256)
namespace: default      # key expressions mimir/<namespace>/...
base_port: 7447         # MIMIR_ZENOH_BASE_PORT of the stack; the agent listens on base_port (the world's slot)
unix_dir: null          # or the stack's MIMIR_ZENOH_UNIX_DIR
connect_timeout_s: 60.0 # initialize(): wait this long for the planner's liveliness token
plan_timeout_s: 60.0    # compute_trajectory(): wait this long for the frame's Plan
lidar: true             # false for scenes without LiDAR (navhard stage 2, private test: lidar_path None)
# The log pickles, for each scene's timestamp (served on the car's schedule: fresh guidance on even 0.5 s steps,
# goal-cache extension on odd ones, whatever order NAVSIM calls in); null: fresh guidance on every scene.
navsim_log_path: ${navsim_log_path}

# NAVSIM v2 passes the output sampling to AbstractAgent; v1 ignores it (delete this block on the v1.1 branch).
# Anything but 8 poses 0.5 s apart is refused with an error (the networks plan exactly that).
trajectory_sampling:
  _target_: nuplan.planning.simulation.trajectory.trajectory_sampling.TrajectorySampling
  _convert_: 'all'
  time_horizon: 4
  interval_length: 0.5
