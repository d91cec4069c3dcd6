"""The paper's baselines as ``algorithm`` choices of a task file, run by the same scheduler and store.

* ``flat`` (``baselines.flat``): one policy for the whole task, trained by the task's learner with its
  shaped objective, no regions in between.

Each baseline is a job graph over the same stages as A-AVI, so its runs resume, share artifacts by
key and fill the same evaluations table (success rate, discounted return, samples counted as
facts §7.1 counts them, wall seconds).
"""
