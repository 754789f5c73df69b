"""Triggering policies for the recompute-or-hold environments (periodic, event-triggered, learned).

The agents arrive with the trigger environments; this package is the place they live.
"""
