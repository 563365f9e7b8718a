"""MuJoCo Franka Panda, the four FLAME tasks and the sim node (see DESIGN.md §3.1, §4, §5)."""
