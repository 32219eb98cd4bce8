"""stack_common package."""
