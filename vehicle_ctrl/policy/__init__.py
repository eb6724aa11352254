"""Policies as files: the format training writes and the runtime loads (format), its compiled step (step), the
rule-based tracker (tracker).

Its own package so that `learn` and `runtime` both import it and neither imports the other.
"""
