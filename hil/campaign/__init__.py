"""Validation campaigns: many closed-loop runs over axes, judged by criteria (`hil sweep`)."""
