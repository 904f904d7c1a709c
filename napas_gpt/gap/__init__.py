"""napas_gpt.gap"""
