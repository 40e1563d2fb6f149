# Sourced by experiments/gpu_planner.sh and experiments/gpu_spread.sh: the planner settings of
# docs/planner.md, as extreme_command.py flags, named once.
GUARD="--tilt-guard 0 --guard-samples"  # the tilt guard inside the search
NLG="--search-near-limit 0.1 $GUARD"  # the per-call search with the guard inside it
GOV="--act policy --samples 0 --elites 10 --command-weight 0.5"  # the reference governor over the policy
# the governor first, then the per-call search around the policy under the governed command (GNS: all
# but the governor's command weight; GNU: that without the tilt guard)
GNU="--governor-iterations 6 --governor-elites 10 --search-near-limit 0.05"
GNS="$GNU $GUARD"
GNL="$GNS --command-weight 0.5"
GTR="$GNU --command-weight 0.25 --action-trust-region 0.5"  # setting A: that without the guard, within 0.5 of the centre plan
