"""reference_node package."""
