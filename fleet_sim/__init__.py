"""fleet_sim: pymunk continuous-dynamics validation of SCRIMP plans on ground vehicles.

Not built yet: it arrives with the issue "fleet_sim: continuous-dynamics validation".
"""
