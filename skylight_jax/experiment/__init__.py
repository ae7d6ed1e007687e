"""The experiment: config and presets, scenarios, evaluation, results, figures."""
