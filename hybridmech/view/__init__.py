"""Pictures of mechanisms and runs: headless renders (``render``), replay videos with a
predictor's error (``video``) and the one-file HTML report (``report``)."""
