"""Ray for the two jobs that outgrow one machine: `waiter bench --ray` and `waiter train --seeds`.

Needs the [cluster] extra (``pip install "waiter[cluster]"``: Ray with Tune). Ray is imported only
here, and only when asked for.

Bench: each (method, scenario draw) episode is one Ray task calling
``planners.bench.run_episode_spec``, whose result depends only on (method, draw, seed). Each worker
process keeps its own ``planners.bench.Methods`` (``worker_methods``): the RL policy loaded once, the
naive duration found once, and the motions of the last scenarios it planned, each plan with the OCP
it built and compiled (the paper family's draws repeat: one plan and one C compile per worker).

Retries: a task whose worker or node died (``WORKER_DIED``) is submitted again by the driver, up to
``ClusterConfig.max_retries`` times (``as_completed``), so the driver knows which episode or seed
ran twice and reports it. The tasks themselves have Ray's ``max_retries=0``: Ray's own retry would
hide the second attempt, and telling it apart from inside the task needs an actor, one more
process to start before the first episode.

Train: each seed is one Ray task that calls ``planners.rl.train`` in a temporary folder and returns
the files it wrote, which the driver writes under ``--out``; with a hyperparameter grid
(``grid_configs``: the rl-zoo3 YAML of ``--hyperparams`` with Tune's ``{grid_search: [...]}``
values), each (grid point, seed) is a Ray Tune trial instead. ``train_summary.json`` / ``.md`` give
each run's final evaluation (``TrainResult.success_rate``, ``t_e_mean_s``) and, per grid point,
their mean ± sample standard deviation over the seeds.

Results always land on the machine that runs the command: workers return them, they write nothing
the driver needs (Tune keeps its trial records under ``--out/tune``).
"""
