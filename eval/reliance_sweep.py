"""Plain FastWAM's reliance on vision in each setting tried for a study whose base policy
uses its images (see lerobot_gaussianwam/study/sweep.py):

    python eval/reliance_sweep.py                               # every setting, then the summary
    python eval/reliance_sweep.py --settings='[default_250]'    # one setting, then the summary
"""

from lerobot_gaussianwam.study.sweep import main

if __name__ == "__main__":
    main()
