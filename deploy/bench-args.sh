# Sourced by the benchmark scripts: the `roved train` settings of one
# benchmark run, into the array RUN_ARGS. A VLE method gets one labeller
# replica (the own VLE); the metrics ports sit 2000 above the Zenoh ports.
# Usage: run_args TASK STEPS EVAL_EVERY EVAL_EPISODES BUDGET SEED METHOD BASE_PORT
run_args() {
  local task=$1 steps=$2 every=$3 episodes=$4 budget=$5 seed=$6 method=$7 port=$8
  RUN_ARGS=(--set env.task="\"$task\"" --set run.total_env_steps="$steps" --set actor.eval_every="$every"
    --set actor.eval_episodes="$episodes" --set oracle.budget="$budget" --set run.seed="$seed"
    --set run.method="\"$method\"")
  case "$method" in
    roved*|vle-reward) RUN_ARGS+=(--set vle.replicas=1) ;;
  esac
  RUN_ARGS+=(--set zenoh.base_port="$port" --set zenoh.metrics_base_port=$((port + 2000)))
}
