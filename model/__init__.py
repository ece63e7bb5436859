"""The two-branch PREFAIL risk network.

Not built yet: it arrives with the training issue. Only the package exists so the layout installs.
"""
