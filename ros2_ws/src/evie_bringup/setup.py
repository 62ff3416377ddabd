from glob import glob

from setuptools import find_packages, setup

package_name = 'evie_bringup'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/scenarios', glob('scenarios/*.yaml')),
        ('share/' + package_name + '/examples', glob('examples/*.csv')),
        ('share/' + package_name + '/campaigns', glob('campaigns/*.yaml')),
        ('share/' + package_name + '/layouts', glob('layouts/*.json')),
        ('share/' + package_name + '/security', glob('security/*.xml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='EVIE developers',
    maintainer_email='evie-dev@example.com',
    description='Starting the EVIE stack from Python',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'stack = evie_bringup.runners.stack:main',
            'simulate = evie_bringup.runners.simulate:main',
            'record = evie_bringup.bag_tools.record:main',
            'replay = evie_bringup.bag_tools.replay:main',
            'report = evie_bringup.analysis.report:main',
            'info = evie_bringup.bag_tools.info:main',
            'export = evie_bringup.bag_tools.export:main',
            'import = evie_bringup.bag_tools.rig_import:main',
            'campaign = evie_bringup.campaigns.cli:main',
            'live = evie_bringup.live.cli:main',
        ],
    },
)
