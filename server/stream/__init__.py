"""The participant's 3D view: a viser scene per participant, its chase camera, the proxy that
brings viser through the app's single origin, and replay of logged trials."""
