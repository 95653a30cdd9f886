"""Real-robot trials (banana on a plate; mirrors ``lerobot_ext/libero``): ``features`` (the 8-D scene
features of a frame, a table of many, overlays), ``synthetic`` (frames with known poses, written into a
LeRobotDataset), ``criticality`` (the ``real_robot`` preset fitted on features and outcomes), ``plan``
(candidate configurations, the eps-mixture draw of trials, plan files and sheet), ``outcomes``
(recorded outcomes, validated or entered interactively; the IS estimate), ``curate`` (successful trials'
episodes as a curated dataset), ``cli`` (``crit-trials``).
The public names are exported by :mod:`lerobot_ext`.
"""
