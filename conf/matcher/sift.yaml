# Re-identification matcher for goal, start and re-acquisition.
name: sift
