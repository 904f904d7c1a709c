# The digital twin of NAPAS. Every value is the default of its class, read by
# napas_gpt.twin.config into twin/base_napas (the one source):
#   mass, inertia, gravity          napas_gpt.constants
#   effects.<name>.*                the effect's __init__ (napas_gpt/twin/effects.py: static,
#                                   napas_gpt/twin/loop_effects.py: loop effects, off by default)
#   drift.*, sensors.*              napas_gpt.twin.plant.AirMountDrift, Sensors
# Show them all: python scripts/generate.py --cfg job --package twin
# Override any key, e.g. twin.effects.tilt_trend.scale=2 twin.effects.force_crosstalk.enabled=true
# Add your own effect: +twin.effects.my_effect._target_=mylab.MyEffect (napas_gpt.effects.StaticEffect)
defaults:
  - base_napas
  - _self_
