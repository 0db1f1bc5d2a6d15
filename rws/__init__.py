"""The rws application: the `rws` command line, the offline experiment and its report, live orchestration.

It sits on top: it imports services and common, nothing below imports it.
"""
