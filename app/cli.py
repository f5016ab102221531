"""semslam-app: placeholder replaced below."""
def main():
    return 0
