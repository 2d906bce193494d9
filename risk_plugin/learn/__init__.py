"""Training, evaluation, cross-validation, studies, reports and figures."""
