"""The paper's experiment: headless (plant + controller in one process) and over the graph."""
