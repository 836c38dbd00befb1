"""Keyframe annotation (from privileged phases or human files) and arrow/circle cue rendering."""
