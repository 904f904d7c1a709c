"""napas_gpt.data"""
