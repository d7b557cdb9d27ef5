"""Camera model, AprilTag localization of the strip, printable tags and the vision success judge.

Nothing here imports cv2 or pupil_apriltags at module level: the real camera and detector
import them when they are built.
"""
