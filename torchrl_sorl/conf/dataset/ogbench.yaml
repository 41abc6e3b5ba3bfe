# @package _global_
# An OGBench single task (the default): its official file, or generated locally once (task.generate); which task
# is ogbench=<environment> task_id=<N>, or task=<OGBench task name>.
task:
  source: ogbench
