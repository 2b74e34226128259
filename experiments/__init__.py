"""The paper's experiments (section 5 and supplementary C) as scripts that write results/.

    python -m experiments.run_all --profile quick    # tiny budgets, minutes (the test runs this)
    python -m experiments.run_all --profile full     # the training/testing circuits, hours

Each `experiments/<nn>_<name>.py` has `main(profile, results)`; `common.py` holds the
budget profiles, the run cache (results/runs/<name>, trained once, reused by every
experiment), the pooled evaluation sweeps and the JSON / Markdown writers; `probes.py`
the jitted analyses of trained policies (sub-policy outputs, gradients, reference
episodes, the meta-controller); `plots.py` the figures (matplotlib, or Pillow without it).
"""
