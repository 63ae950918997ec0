"""An Airflow DAG that runs the rlpipe pipeline one stage per task.

Copy this file into Airflow's ``dags/`` folder (rlpipe installed in the workers' environment)
and set ``RLPIPE_CONFIG`` to the pipeline TOML (its ``[run].root`` is the artifact store every
worker can read). Each task is ``rlpipe run --config $RLPIPE_CONFIG --only STAGE``: it uses the
artifacts its upstream tasks published and does nothing when its own artifact already exists,
so a retried or re-triggered run does only the missing work. The ``gate`` task is
``rlpipe gate``: it fails (exit 1 block, 2 inconclusive) when a candidate may not ship, which
stops whatever a user hangs downstream of it (a deploy task).
"""

from __future__ import annotations

import os
from datetime import datetime, timedelta

from airflow.providers.standard.operators.bash import BashOperator
from airflow.sdk import DAG

from pipeline.schedule import stage_commands, stage_edges

CONFIG = os.environ.get("RLPIPE_CONFIG", "/srv/rlpipe/pipeline.toml")

with DAG(
    dag_id="rlpipe",
    description="logs -> datasets -> policies -> off-policy estimates -> ship/block gates",
    schedule="@daily",
    start_date=datetime(2026, 1, 1),
    catchup=False,
    max_active_runs=1,
    default_args={"retries": 1, "retry_delay": timedelta(minutes=5)},
    tags=["rlpipe"],
) as dag:
    tasks = {
        name: BashOperator(task_id=name, bash_command=command)
        for name, command in stage_commands(CONFIG).items()
    }
    for upstream, downstream in stage_edges(CONFIG):
        tasks[upstream] >> tasks[downstream]
