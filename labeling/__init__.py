"""Historical-backtracking labeller (t_fail, t_stop, risk curves, datasets).

Not built yet: it arrives with the labelling issue. Only the package exists so the layout installs.
"""
