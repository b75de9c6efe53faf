"""The CPU study: FastWAM with and without Gaussian distillation, measured on LIBERO.

    python eval/cpu_study.py                      # the whole study, about 3 hours on 2 cores
    python eval/cpu_study.py --stages='[report]'  # the report again from finished stages

Resumable: a rerun skips every finished stage (and inside a stage, every finished
recording, training run and model), so it can run in pieces. Writes the report
(``--report``, default docs/cpu_study.md, its figures in docs/cpu_study/) and keeps
everything else under ``--output_dir``. See lerobot_gaussianwam/study/runner.py.
"""

from lerobot_gaussianwam.study.runner import main

if __name__ == "__main__":
    main()
