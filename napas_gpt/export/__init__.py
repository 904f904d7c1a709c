"""napas_gpt.export"""
