"""napas_gpt.sim"""
