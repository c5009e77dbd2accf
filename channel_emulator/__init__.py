"""channel_emulator"""
