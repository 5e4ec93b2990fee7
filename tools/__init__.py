"""Operator tools that are not part of the deployment: the CPU hog (`python -m tools.hog`)
and the TCP relay the soak and the link tests put in the vehicle link."""
