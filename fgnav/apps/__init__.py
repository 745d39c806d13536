"""Applications: end-to-end commands built on the estimators (protocol, scoring, reports)."""
