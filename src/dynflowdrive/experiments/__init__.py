"""Experiments: the ablation suites (``suites``), running them (``runs``), their tables (``reports``) and
the README's main job (``main_job``)."""
