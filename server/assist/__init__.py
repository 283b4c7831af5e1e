"""Assistance policies (none, blended, PSN) and learnability estimators phi_zpd."""
