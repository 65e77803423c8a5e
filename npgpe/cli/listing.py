"""``npgpe list``: the tasks, the learners and their hyper-parameters with defaults on each task;
with ``--task T``, that task alone and each learner's predicted cost on it (the cost ladder's model)."""

from __future__ import annotations

from npgpe.cli.common import UsageError


#: The ladder times an episodic method in its horizon form (tools/bench_cost_ladder.py); on a task whose episodes
#: end sooner than that, its update (once per generation) comes more often per step (docs/SUITE.md).
HORIZON_NOTE = ("learners with a horizon: timed with each candidate held `horizon` steps and one update per "
                "generation; on an episodic task a candidate holds one episode, so where episodes are shorter "
                "than `horizon` the update's share of the cost per step grows by up to horizon / episode length "
                "(and shrinks where they are longer)")


def add_parser(commands) -> None:
    parser = commands.add_parser("list", help="tasks, learners and their hyper-parameters with defaults")
    parser.add_argument("--task", default=None,
                        help="one task, with each learner's predicted time per step and memory per trial on it")


def run(args) -> int:
    import tasks
    from npgpe.algorithms import learner_names
    from npgpe.training import controller_for, default_hparams
    from npgpe.training.cost_model import predict

    if args.task is not None and args.task not in tasks.names() and not args.task.startswith(tasks.GYM_PREFIX):
        raise UsageError(f"list: unknown task {args.task!r}; known: {', '.join(tasks.names())}")
    for task in [args.task] if args.task is not None else tasks.names():
        try:
            spec = tasks.get(task)
        except ValueError as error:
            raise UsageError(f"list: {error}") from None
        options = ", ".join(f"{k}={o.default}" for k, o in spec.options.items()) or "none"
        print(f"task {task}: {spec.description}  (task options: {options})")
        n = controller_for(task).n_params if args.task is not None else None
        if n is not None:
            print(f"  n = {n} controller weights; predicted cost per trial from the cost ladder (one learner step, "
                  f"physics excluded, one core; docs/RESULTS.md)")
            print(f"  {HORIZON_NOTE}")
        for name in learner_names():
            defaults = " ".join(f"{k}={v}" for k, v in default_hparams(name, task).items())
            cost = "" if n is None else f"[{predict(name, n).describe()}]  "
            print(f"  {name:<13} {cost}{defaults}")
    return 0
